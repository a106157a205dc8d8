"""Errors a user can cause. The CLI prints them as one clear message, without a traceback."""


class UserError(Exception):
    """A mistake in a user's input (a file, an argument): the message names it and says what is wrong."""


class DataError(UserError):
    """A data root, image, JSON file or label that does not follow the PairUAV format."""
