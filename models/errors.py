"""Errors a user can fix: the CLI prints them as one line and exits with code 2."""


class BadInput(ValueError):
    """Bad outside data (file, array, config): the message names the input and the problem."""
