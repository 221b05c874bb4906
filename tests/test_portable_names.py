"""Every file of the repository can be checked out on Windows: no path part has a reserved device name."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RESERVED = re.compile(r"(CON|PRN|AUX|NUL|COM[1-9]|LPT[1-9])", re.IGNORECASE)
"""Windows device names: reserved as a file or folder name whatever the extension (`aux.py`, `Con.tar.gz`)."""


def reserved_parts(path: str) -> list[str]:
    """The parts of a repository path whose stem (the name up to its first dot) is a reserved device name."""
    return [part for part in path.split("/") if RESERVED.fullmatch(part.split(".")[0].rstrip(" "))]


def test_reserved_parts_are_found_in_any_case_and_extension():
    assert reserved_parts("tp_plugin/models/aux.py") == ["aux.py"]
    assert reserved_parts("Con/x.txt") == ["Con"] and reserved_parts("docs/lpt1.tar.gz") == ["lpt1.tar.gz"]
    assert reserved_parts("tp_plugin/models/aux_head.py") == [] and reserved_parts("COM10.py") == []
    assert reserved_parts("auxiliary/console.md") == []


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(), reason="not a git checkout")
def test_no_file_in_the_repository_has_a_windows_reserved_name():
    """Tracked files and the files git would add (not ignored), as they are in this working tree."""
    listed = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=ROOT,
                            capture_output=True, check=True).stdout.decode().split("\0")
    present = [p for p in listed if p and (ROOT / p).exists()]  # a deleted file is gone from the next checkout
    assert len(present) > 100
    bad = {p: reserved_parts(p) for p in present if reserved_parts(p)}
    assert not bad, f"Windows cannot check these out (reserved device names): {bad}"
