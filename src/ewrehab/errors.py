"""Exceptions that mean 'the user gave bad input' (the CLI turns them into exit code 2)."""


class UserInputError(ValueError):
    """Bad configuration, file or data supplied by the user; the message is one line."""
