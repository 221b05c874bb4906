"""Atomic writes: a file through a temp file in the target's folder, then os.replace; a folder
through a hidden sibling staging folder renamed into place (`StagedDir`).

A reader never sees a half-written file or folder, and an interrupted write leaves the old one (or
none) behind. Results get the usual permissions (minus the umask), not mkstemp's 0o600 / mkdtemp's 0o700.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from types import TracebackType


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write `data` to `path` atomically; OSError (missing folder, no permission) leaves nothing behind."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as out:
            out.write(data)
        os.chmod(tmp, 0o666 & ~_current_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 `text` to `path` atomically."""
    return write_bytes_atomic(path, text.encode("utf-8"))


class DestinationError(ValueError):
    """The output directory cannot be (re)written: a file, or a folder holding something else."""


class StagedDir:
    """A context manager yielding a staging folder for ``dest``; `publish()` makes it ``dest``.

    `check(dest)` raises unless ``dest`` may be (re)written; it runs on entry and again before the
    rename. A non-empty ``dest`` that passes it is moved aside, replaced, then deleted. Leaving the
    `with` block without publishing removes the staging folder and the parent folders it created.
    """

    def __init__(self, dest: str | os.PathLike[str], check: Callable[[Path], None]) -> None:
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
        self.path.chmod(0o777 & ~_current_umask())  # mkdtemp makes it 0o700; the shipped folder gets the usual mode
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
