"""Exceptions that mean 'the user gave bad input' (the CLI turns them into exit code 2)."""


class UserInputError(ValueError):
    """Bad configuration, file or data supplied by the user; the message is one line."""


class DeviceError(UserInputError):
    """A device could not be found, reached or configured (wrong name, address, node id or
    wiring); the message names the device and the step that failed, on one line."""
