"""All-or-nothing export folders: tp_plugin.atomic.StagedDir with the export's destination check.

`StagedDir(dest)` checks the destination first (absent, empty, or an earlier export), creates
``.<name>.staging-XXXX`` next to it, and on `publish()` renames it onto ``dest``. A previous export
is moved aside, replaced, then deleted, so a reader sees either the old or the new directory,
never a half-written one. Leaving the `with` block without publishing removes the staging folder
and any parent folders it had to create: a refused export leaves nothing behind.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from tp_plugin.atomic import DestinationError
from tp_plugin.atomic import StagedDir as _StagedDir

from .manifest import MANIFEST_NAME

__all__ = ["DestinationError", "StagedDir", "check_destination"]


def check_destination(dest: Path) -> None:
    """Raise DestinationError unless dest is absent, an empty folder, or an earlier export."""
    if dest.exists() or dest.is_symlink():
        if not dest.is_dir():
            raise DestinationError(f"{dest}: exists and is not a directory")
        entries = list(dest.iterdir())
        if entries and not (dest / MANIFEST_NAME).is_file():
            raise DestinationError(f"{dest}: directory is not empty and holds no earlier export "
                                   f"({MANIFEST_NAME}); refusing to overwrite it")
    for parent in dest.parents:
        if parent.exists():
            if not parent.is_dir():
                raise DestinationError(f"{parent}: exists and is not a directory")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise DestinationError(f"{parent}: not writable")
            break


class StagedDir(_StagedDir):
    """tp_plugin.atomic.StagedDir whose check defaults to `check_destination` (an export folder)."""

    def __init__(self, dest: str | os.PathLike[str], check: Callable[[Path], None] = check_destination) -> None:
        super().__init__(dest, check)
