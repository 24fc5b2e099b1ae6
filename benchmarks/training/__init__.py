"""Scripts that build the training data, train the shipped weights and select checkpoints."""
