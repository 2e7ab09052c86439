"""The one exception type for bad user input (files, flags): the CLI prints it as one line, exit 2."""


class UserInputError(Exception):
    """A user-supplied file or flag is wrong. The message names what, where and what was expected."""

    exit_code = 2
