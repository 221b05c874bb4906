"""The study's records in git: each finished run's test result, config and curves, so that the tables outlive
the run folders (runs/ is not committed; a machine that goes away takes it along, as the first runs of the
second world went).

    benchmarks/study_results/<root name>/<run name>.json

holds the run's test.json (every split, the training record), its config.json, calibration.json and its
curves (train: step and mean loss; eval: step, NDS and mAP), written atomically when `study.py run` tests a
run. `study.py report` reads a run's folder first and this record where the folder is gone. A record whose
"recovered" field is set was rebuilt from what was left of a lost run (its text says from what): the weights
index's test metrics and training record, docs/study.md's tables.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from tp_plugin.atomic import write_text_atomic

ARCHIVE = Path(__file__).resolve().parent / "study_results"


def record_path(root: Path, run_name: str, archive: Path = ARCHIVE) -> Path:
    return archive / root.name / f"{run_name}.json"


def curves(metrics_file: Path) -> dict[str, list[list[float]]]:
    """The training loss (mean over the logging window) and the val NDS / mAP against the step."""
    rows = [json.loads(line) for line in metrics_file.read_text().splitlines() if line.strip()]
    return {"train": [[r["step"], r["loss_mean"]] for r in rows if r.get("kind") == "train" and "loss_mean" in r],
            "eval": [[r["step"], r["NDS"], r["mAP"]] for r in rows if r.get("kind") == "eval"]}


def archive_run(run_dir: Path, root: Path, archive: Path = ARCHIVE) -> Path:
    """Write the record of a tested run (its test.json must exist) and return its path."""
    record: dict[str, Any] = {"test": json.loads((run_dir / "test.json").read_text())}
    for key, name in (("config", "config.json"), ("calibration", "calibration.json")):
        if (run_dir / name).is_file():
            record[key] = json.loads((run_dir / name).read_text())
    if (run_dir / "metrics.jsonl").is_file():
        record["curves"] = curves(run_dir / "metrics.jsonl")
    path = record_path(root, run_dir.name, archive)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, json.dumps(record, indent=1) + "\n")
    return path


def read_record(root: Path, run_name: str, archive: Path = ARCHIVE) -> dict[str, Any] | None:
    path = record_path(root, run_name, archive)
    return json.loads(path.read_text()) if path.is_file() else None


def archived_runs(root: Path, archive: Path = ARCHIVE) -> list[str]:
    """The run names with a record for the study folder `root`."""
    folder = archive / root.name
    return sorted(p.stem for p in folder.glob("*.json")) if folder.is_dir() else []
