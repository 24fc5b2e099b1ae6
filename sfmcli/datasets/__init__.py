"""Dataset readers and writers: pair lists with ground truth, OANet-layout HDF5 training files."""
