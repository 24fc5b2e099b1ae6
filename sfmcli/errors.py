"""User-facing errors: the CLI prints their message on one line and exits non-zero."""


class SfmcliError(Exception):
    """A mistake in the user's input (file, option, weights); the message says what and where."""


class InputError(SfmcliError):
    """Bad input file or option."""


class WeightsError(SfmcliError):
    """Missing, corrupt or incompatible weights."""
