"""The study's tables and plots, from the variants' test.json files (benchmarks/study.py report), or their
records in git (study_archive) where a run folder is gone.

Tables shaped like the paper's: Table 3 (main models, then the motion variants at the ablation
budget), Table 1 (GRU placement), Table 2 (auxiliary task and warp start), Table 4 (AP per class
per distance bin). A variant trained with several seeds shows the mean and, after it, the spread
(max - min) over its seeds. Plots: docs/study_bins.png (mAP per distance bin per model) and
docs/study_curves.png (training loss and val NDS against the step).
"""

from __future__ import annotations

import io
import json
import platform
import statistics
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from docs_section import replace_section
from study_archive import ARCHIVE, archived_runs, curves, read_record

from tp_plugin.atomic import write_bytes_atomic, write_text_atomic

CLASSES = ("Vehicle", "VulnerableVehicle", "Pedestrian")
BINS = ("0-50", "50-100", "100-inf")
SECTION = "## Results"


def _runs_of(name: str, run_names: Sequence[str]) -> list[str]:
    return sorted(r for r in run_names if r == name or r.startswith(f"{name}-s"))


def load_results(root: Path, variants: Sequence[Any], archive: Path = ARCHIVE) -> dict[str, list[dict[str, Any]]]:
    """Per variant name, the test.json of each finished seed (seed 0 first): from its run folder, or from the
    study's record in git (study_archive) where the folder is gone."""
    folders = [p.parent.name for p in root.glob("*/test.json")]
    records = archived_runs(root, archive)
    out: dict[str, list[dict[str, Any]]] = {}
    for v in variants:
        found = []
        for run in _runs_of(v.name, sorted(set(folders) | set(records))):
            if run in folders:
                found.append(json.loads((root / run / "test.json").read_text()))
            else:
                found.append((read_record(root, run, archive) or {})["test"])
        if found:
            out[v.name] = found
    return out


def values(results: list[dict[str, Any]], key: Sequence[str]) -> list[float]:
    """The metric at `key` of each seed; a class or bin without ground truth (None) is left out."""
    found = []
    for r in results:
        x: Any = r
        for k in key:
            x = None if x is None else x[k]
        if x is not None:
            found.append(float(x))
    return found


def cell(results: list[dict[str, Any]], key: Sequence[str]) -> str:
    xs = values(results, key)
    if not xs:
        return "—"
    if len(xs) == 1:
        return f"{xs[0]:.3f}"
    return f"{statistics.mean(xs):.3f} ± {max(xs) - min(xs):.3f}"


def row(label: str, results: list[dict[str, Any]], keys: Sequence[Sequence[str]], extra: Sequence[str] = (),
        pre: Sequence[str] = ()) -> str:
    """A table row: label, the `pre` columns, one cell per metric key, then `extra`."""
    seeds = len(results)
    name = label if seeds == 1 else f"{label} ({seeds} seeds)"
    return "| " + " | ".join([name, *pre, *(cell(results, k) for k in keys), *extra]) + " |"


def budget(results: list[dict[str, Any]], chain: Sequence[list[dict[str, Any]]] = ()) -> str:
    """Steps / minutes of the variant (seed 0), then of it with the variants it starts from (`chain`, each one's
    results, oldest first, the variant's own last) when there are any."""
    t = results[0]["training"]
    own = f"{t['steps']} / {t['elapsed_min']:g}"
    lost = results[0].get("lineage_training")  # a recovered record: its lineage's totals as docs/study.md had them
    if len(chain) < 2 and lost:
        return f"{own} ({lost['steps']} / {lost['elapsed_min']:.1f} with its starts)"
    if len(chain) < 2:
        return own
    steps = sum(r[0]["training"]["steps"] for r in chain)
    minutes = sum(r[0]["training"]["elapsed_min"] for r in chain)
    return f"{own} ({steps} / {minutes:.1f} with its starts)"


SUMMARY = (("NDS",), ("mATE",), ("mASE",), ("mAOE",), ("mAP",))
SUMMARY_NDS_FIRST = (("NDS",), ("mAP",), ("mATE",), ("mASE",), ("mAOE",))
PER_CLASS = tuple(("classes", c, "AP") for c in CLASSES)


def table3(res: dict[str, list[dict[str, Any]]], labels: dict[str, str], hz: dict[str, Any],
           lineage: Callable[[str], list[str]] | None = None) -> list[str]:
    """Table 3; `lineage(name)` (the variants a main model starts from, then itself) adds the totals."""
    head = ["| Model | NDS | mATE | mASE | mAOE | mAP | AP Vehicle | AP Vuln. vehicle | AP Pedestrian "
            "| Hz lite-120m | Hz zod-120m | steps / min (with the variants it starts from) |",
            "|" + " --- |" * 1 + " ---: |" * 11]
    lines = ["### Table 3: the main models (test split)", "", *head]
    for name in ("pointpillars", "mf_pointpillars", "timepillars_conv"):
        if name in res:
            starts = lineage(name) if lineage else []
            chain = [res[n] for n in starts] if all(n in res for n in starts) else []
            h = hz.get(labels_model(name), {})
            lines.append(row(labels[name], res[name], SUMMARY + PER_CLASS,
                             [_hz(h, "lite-120m"), _hz(h, "zod-120m"), budget(res[name], chain)]))
    motion = [row(labels[name], res[name], SUMMARY + PER_CLASS, [budget(res[name])])
              for name in ("abl_conv", "abl_interpolation", "abl_preprocessing") if name in res]
    if motion:  # Table 3b only once one of its variants is finished
        lines += ["", "### Table 3b: TimePillars motion variants at the ablation budget (test split)", "",
                  "| Model | NDS | mATE | mASE | mAOE | mAP | AP Vehicle | AP Vuln. vehicle | AP Pedestrian "
                  "| steps / min |", "| --- |" + " ---: |" * 9, *motion]
    return lines


OOD_SPLITS = (("test", "test"), ("heldout_sensor", "held-out sensor"), ("v1_world", "first world (v1)"))


def table_ood(res: dict[str, list[dict[str, Any]]], labels: dict[str, str], heldout: str) -> list[str]:
    """mAP and NDS of the main models on the test split and the two out-of-distribution splits."""
    names = [n for n in ("pointpillars", "mf_pointpillars", "timepillars_conv") if n in res]
    if not any("splits" in r for n in names for r in res[n]):
        return []
    cols = [f"mAP {label}" for _, label in OOD_SPLITS] + [f"NDS {label}" for _, label in OOD_SPLITS]
    lines = [f"### Table 3c: out of distribution (the test scenes seen by `{heldout}` only, a sensor left out of "
             "training; the first world's test split)", "",
             "| Model | " + " | ".join(cols) + " |", "| --- |" + " ---: |" * len(cols)]
    for name in names:
        keys = [("splits", split, metric) for metric in ("mAP", "NDS") for split, _ in OOD_SPLITS]
        lines.append(row(labels[name], res[name], keys))
    return lines


def table_more(res: dict[str, list[dict[str, Any]]], variants: Sequence[Any]) -> list[str]:
    """The finished variants outside the paper's tables (further cosines and the like), against the test split
    and the two out-of-distribution splits, with their own budget."""
    lines = ["### Further variants (not in the paper's tables; test split, calibrated)", "",
             "| Model | NDS | mAP | mAOE | AP Vehicle | AP Vuln. vehicle | AP Pedestrian | mAP held-out sensor "
             "| mAP first world (v1) | steps / min |", "| --- |" + " ---: |" * 9]
    for v in variants:
        if not v.tables and v.name in res:
            keys = [("NDS",), ("mAP",), ("mAOE",), *PER_CLASS, ("splits", "heldout_sensor", "mAP"),
                    ("splits", "v1_world", "mAP")]
            lines.append(row(f"{v.label} (`{v.name}`)", res[v.name], keys, [budget(res[v.name])]))
    return lines


def labels_model(name: str) -> str:
    return {"pointpillars": "pointpillars", "mf_pointpillars": "mf_pointpillars"}.get(name, "timepillars")


def _hz(h: dict[str, Any], preset: str) -> str:
    ms = h.get(preset)
    return "—" if ms is None else f"{1000.0 / ms:.1f}"


def small_table(title: str, res: dict[str, list[dict[str, Any]]], labels: dict[str, str], names: Sequence[str],
                extra_cols: Sequence[str] = (), extra: dict[str, Sequence[str]] | None = None) -> list[str]:
    lines = [title, "", "| Model | " + "".join(f"{c} | " for c in extra_cols) + "NDS | mAP | mATE | mASE | mAOE "
             "| steps / min |", "|" + " --- |" * (1 + len(extra_cols)) + " ---: |" * 6]
    for name in names:
        if name in res:
            lines.append(row(labels[name], res[name], SUMMARY_NDS_FIRST, [budget(res[name])],
                             pre=(extra or {}).get(name, ())))
    return lines


def table4(res: dict[str, list[dict[str, Any]]], labels: dict[str, str]) -> list[str]:
    cols = [(b, c) for c in CLASSES for b in BINS]
    lines = ["### Table 4: AP per class and distance bin (test split)", "",
             "| Model | " + " | ".join(f"{c} {b}" for b, c in cols) + " | mAP 0-50 | mAP 50-100 | mAP 100-inf |",
             "| --- |" + " ---: |" * (len(cols) + 3)]
    for name in ("pointpillars", "mf_pointpillars", "timepillars_conv"):
        if name in res:
            keys = [("bins", b, c) for b, c in cols]
            mean_bins = [f"{statistics.mean(m):.3f}" if (m := bin_map(res[name], b)) else "—" for b in BINS]
            lines.append(row(labels[name], res[name], keys, mean_bins))
    return lines


def bin_map(results: list[dict[str, Any]], b: str) -> list[float]:
    """mAP of one distance bin per seed: the mean AP over the classes with ground truth in the bin."""
    out = []
    for r in results:
        aps = [float(r["bins"][b][c]) for c in CLASSES if r["bins"][b].get(c) is not None]
        if aps:
            out.append(statistics.mean(aps))
    return out


def plot_bins(res: dict[str, list[dict[str, Any]]], labels: dict[str, str], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in ("pointpillars", "mf_pointpillars", "timepillars_conv", "abl_conv", "abl_interpolation",
                         "abl_preprocessing", "abl_before_backbone") if n in res]
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / max(len(names), 1)
    for i, name in enumerate(names):
        ys = [statistics.mean(m) if (m := bin_map(res[name], b)) else 0.0 for b in BINS]
        ax.bar([k + i * width for k in range(len(BINS))], ys, width, label=labels[name])
    ax.set_xticks([k + 0.4 - width / 2 for k in range(len(BINS))], [f"[{b.replace('-', ', ')})" for b in BINS])
    ax.set_ylabel("mAP (test split)")
    ax.set_xlabel("distance bin (m)")
    ax.legend(fontsize=7)
    ax.set_title("mAP per distance bin")
    _save(fig, out)


def plot_curves(root: Path, names: Sequence[str], labels: dict[str, str], out: Path,
                archive: Path = ARCHIVE) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for name in names:
        path = root / name / "metrics.jsonl"
        curve = curves(path) if path.is_file() else (read_record(root, name, archive) or {}).get("curves")
        if not curve:
            continue
        a.plot([r[0] for r in curve["train"]], [r[1] for r in curve["train"]], label=labels[name], lw=0.8)
        b.plot([r[0] for r in curve["eval"]], [r[1] for r in curve["eval"]], marker="o", label=labels[name])
    a.set_xlabel("step")
    a.set_ylabel("training loss (mean over 10 steps)")
    a.set_yscale("log")
    b.set_xlabel("step")
    b.set_ylabel("val NDS")
    b.legend(fontsize=7)
    _save(fig, out)


def _save(fig: Any, out: Path) -> None:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_bytes_atomic(out, buf.getvalue())


def hz_path(root: Path, archive: Path = ARCHIVE) -> Path:
    """Where the Hz timings of study folder `root` are kept: beside its run records, in git (run folders go
    with the machine)."""
    return archive / f"{root.name}-hz.json"


def measure_hz(root: Path, frames: int = 6, threads: int = 2, archive: Path = ARCHIVE) -> dict[str, Any]:
    """Median onnxruntime frame (ms) of the three models at lite-120m and zod-120m (bench_runtime.bench)."""
    from bench_runtime import bench

    hz: dict[str, Any] = {"threads": threads, "frames": frames, "machine": platform.machine()}
    for model in ("pointpillars", "mf_pointpillars", "timepillars"):
        hz[model] = {}
        for preset in ("lite-120m", "zod-120m"):
            hz[model][preset] = bench(model, preset, frames, threads)["ms"]["total"]
    write_text_atomic(hz_path(root, archive), json.dumps(hz, indent=2) + "\n")
    return hz


def write_report(root: Path, variants: Sequence[Any], docs: Path | None, hz: bool = False,
                 heldout: str = "vlp32c", lineage: Callable[[str], list[str]] | None = None,
                 archive: Path = ARCHIVE) -> int:
    labels = {v.name: v.label for v in variants}
    res = load_results(root, variants, archive)
    if not res:
        print(f"no finished variant under {root} (run `python benchmarks/study.py run` first)")
        return 1
    kept = hz_path(root, archive)
    timing = measure_hz(root, archive=archive) if hz else (json.loads(kept.read_text()) if kept.is_file() else {})
    blocks = [
        table3(res, labels, timing, lineage),
        table_ood(res, labels, heldout),
        small_table("### Table 1: where the memory sits (ablation budget, test split)", res, labels,
                    ("abl_before_backbone", "abl_conv"), ("GRU",),
                    {"abl_before_backbone": ["before backbone"], "abl_conv": ["after backbone"]}),
        small_table("### Table 2: the auxiliary task and the warp's start (ablation budget, test split)", res,
                    labels, ("abl_conv_noaux", "abl_conv", "abl_conv_nowarp_noaux", "abl_conv_nowarp"),
                    ("aux task", "conv start"),
                    {"abl_conv_noaux": ["", "analytic"], "abl_conv": ["✓", "analytic"],
                     "abl_conv_nowarp_noaux": ["", "no warp"], "abl_conv_nowarp": ["✓", "no warp"]}),
        table4(res, labels),
        table_more(res, variants),
    ]
    lines = [SECTION, ""]
    for block in blocks:
        if any(line.startswith("| ") and not line.startswith(("| Model", "| ---")) for line in block):
            lines.extend([*block, ""])  # a table without a finished row is left out
    docs_dir = (docs.parent if docs else root)
    plot_bins(res, labels, docs_dir / "study_bins.png")
    plot_curves(root, [n for n in labels if n in res], labels, docs_dir / "study_curves.png", archive)
    lines += ["![mAP per distance bin](study_bins.png)", "", "![training curves](study_curves.png)", ""]
    missing = [n for n in labels if n not in res]
    if missing:
        lines += [f"No result on record (not run or not finished, or a run folder lost before the records were "
                  f"kept: see Budget): {', '.join(missing)}.", ""]
    text = "\n".join(lines)
    if docs:
        replace_section(docs, SECTION, text)
        print(f"wrote {docs} ({SECTION}), {docs_dir / 'study_bins.png'}, {docs_dir / 'study_curves.png'}")
    else:
        print(text)
    return 0
