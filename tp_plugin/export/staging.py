"""All-or-nothing directory writes: build in a hidden sibling folder, then rename it into place.

`StagedDir(dest)` checks the destination first (absent, empty, or an earlier export), creates
``.<name>.staging-XXXX`` next to it, and on `publish()` renames it onto ``dest``. A previous export
is moved aside, replaced, then deleted, so a reader sees either the old or the new directory,
never a half-written one. Leaving the `with` block without publishing removes the staging folder
and any parent folders it had to create: a refused export leaves nothing behind.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from types import TracebackType

from .manifest import MANIFEST_NAME


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


class DestinationError(ValueError):
    """The output directory cannot be (re)written: a file, or a folder holding something else."""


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


class StagedDir:
    """A context manager yielding a staging folder for ``dest``; `publish()` makes it ``dest``.

    `check(dest)` raises unless ``dest`` may be (re)written; it runs on entry and again before the
    rename (default `check_destination`: absent, empty, or an earlier export).
    """

    def __init__(self, dest: str | os.PathLike[str], check: Callable[[Path], None] = check_destination) -> None:
        self.dest = Path(dest).absolute()
        self.path: Path | None = None
        self.published = False
        self._check = check
        self._created_parents: list[Path] = []

    def __enter__(self) -> Path:
        self._check(self.dest)
        missing = [p for p in self.dest.parents if not p.exists()]
        try:
            for parent in reversed(missing):
                parent.mkdir()
                self._created_parents.append(parent)
            self.path = Path(tempfile.mkdtemp(prefix=f".{self.dest.name}.staging-", dir=self.dest.parent))
        except OSError as exc:  # e.g. a read-only or virtual file system, where os.access says yes to root
            self.__exit__(None, None, None)
            raise DestinationError(f"{self.dest}: cannot be written ({exc.strerror or exc})") from None
        self.path.chmod(0o777 & ~_umask())  # mkdtemp makes it 0o700; the shipped folder gets the usual mode
        return self.path

    def publish(self) -> Path:
        """Rename the staging folder onto the destination (replacing an earlier export)."""
        if self.path is None:
            raise RuntimeError("StagedDir.publish() outside its `with` block")
        self._check(self.dest)
        old: Path | None = None
        if self.dest.exists():
            if any(self.dest.iterdir()):
                old = Path(tempfile.mkdtemp(prefix=f".{self.dest.name}.old-", dir=self.dest.parent))
                os.replace(self.dest, old / "previous")
            else:
                self.dest.rmdir()
        try:
            os.replace(self.path, self.dest)
        except BaseException:
            if old is not None:  # put the previous export back
                os.replace(old / "previous", self.dest)
                shutil.rmtree(old, ignore_errors=True)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self.published = True
        return self.dest

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self.path is not None and not self.published:
            shutil.rmtree(self.path, ignore_errors=True)
            for parent in reversed(self._created_parents):  # innermost first
                try:
                    parent.rmdir()
                except OSError:
                    break
