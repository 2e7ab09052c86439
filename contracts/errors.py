"""The one exception type for bad user input (files, flags): the CLI prints it as one line, exit 2."""

# Every character str.splitlines() breaks on, written as its escape so a message stays one line even when it
# quotes a file's key or value that holds one (a quoted TOML key may contain "\n").
_LINE_BREAKS = {ord(c): repr(c)[1:-1] for c in "\n\r\v\f\x1c\x1d\x1e\x85\u2028\u2029"}


class UserInputError(Exception):
    """A user-supplied file or flag is wrong. The message names what, where and what was expected."""

    exit_code = 2

    def __init__(self, message: str) -> None:
        super().__init__(str(message).translate(_LINE_BREAKS))
