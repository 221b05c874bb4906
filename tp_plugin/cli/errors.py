"""The one error type CLI commands raise for bad input: printed as one line, never a traceback."""


class CLIError(Exception):
    """Bad input or a failed step: `tp <cmd>: error: <message>`, exit `code` (2 by default)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code
