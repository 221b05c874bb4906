"""The one error type CLI commands raise for bad input: printed as one line, never a traceback."""

from __future__ import annotations

import os
import sys
from pathlib import Path


class CLIError(Exception):
    """Bad input or a failed step: `tp <cmd>: error: <message>`, exit `code` (2 by default)."""

    def __init__(self, message: str, code: int = 2) -> None:
        super().__init__(message)
        self.code = code


def check_output(path: str | os.PathLike[str], flag: str) -> Path:
    """`path` as a Path if a file can be written there: its folder exists and it is not a folder itself.

    Commands call this before any work, so a bad output path fails at once, not after a long run.
    """
    out = Path(path)
    if out.is_dir():
        raise CLIError(f"{flag}: {out} is a directory; name a file")
    if not out.parent.is_dir():
        raise CLIError(f"{flag}: folder {out.parent} does not exist")
    return out


def drop_stdout() -> None:
    """Point stdout at /dev/null once its reader has gone (`| head`): later writes and the final flush pass."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (captured output)
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)
