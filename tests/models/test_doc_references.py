"""The model modules point readers only to documents that are in the repository."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "tp_plugin" / "models"
DOC = re.compile(r"[A-Za-z0-9_./-]*[A-Za-z0-9_-]\.md\b")


def test_every_markdown_file_the_model_modules_name_exists():
    named = {(path.relative_to(ROOT).as_posix(), doc) for path in sorted(MODELS.rglob("*.py"))
             for doc in DOC.findall(path.read_text())}
    assert named  # the modules do point to docs (docs/training.md, docs/export.md, ...)
    missing = sorted((where, doc) for where, doc in named if not (ROOT / doc).is_file())
    assert not missing, f"documents named in the code but not in the repository: {missing}"
