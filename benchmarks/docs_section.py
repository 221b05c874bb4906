"""Shared by the benchmark scripts: replace one `## ` section of docs/benchmarks.md, atomically."""

from __future__ import annotations

from pathlib import Path

from tp_plugin.atomic import write_text_atomic


def replace_section(path: Path, heading: str, section: str) -> None:
    """Replace the section that starts with the line `heading` (up to the next `## `), or append it."""
    text = path.read_text() if path.exists() else "# Benchmarks\n"
    lines = text.splitlines(keepends=True)
    start = next((i for i, line in enumerate(lines) if line.rstrip() == heading), None)
    if start is None:
        new = text.rstrip("\n") + "\n\n" + section
    else:
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
        tail = "".join(lines[end:])
        new = "".join(lines[:start]) + section + ("\n" + tail if tail else "")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, new)
