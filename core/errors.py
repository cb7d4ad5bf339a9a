"""The one exception type the CLI turns into a one-line message and an exit code."""


class DebrisTwinError(Exception):
    """A problem with the user's input or data: the message names the file and what is wrong."""

    exit_code = 2


class InputError(DebrisTwinError):
    """Input data that cannot be used as it is (malformed file, missing property, bad value)."""
