"""The evaluation report: a text table shaped like the paper's Tables 3 and 4, and the JSON contract.

JSON (stable)::

    {"NDS", "mAP", "mATE", "mASE", "mAOE",
     "classes": {"Vehicle": {"AP", "ATE", "ASE", "AOE"}, ...},
     "bins": {"0-50": {"Vehicle": AP, ...}, "50-100": {...}, "100-inf": {...}},
     "zod_devkit_summary": {"NDS", "mAP", "mATE", "mASE", "mAOE"}}

Every class of CLASS_NAMES is present; a class without ground truth (in range, or in a bin) is
null. ``zod_devkit_summary`` is an addition to the contract: the summary as the ZOD devkit prints
it (TP errors divided over its 27 class names), for comparison with published numbers.
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

from tp_plugin.atomic import write_text_atomic
from tp_plugin.data.types import CLASS_NAMES
from tp_plugin.eval.metrics import EvalResult

SUMMARY_KEYS = ("NDS", "mAP", "mATE", "mASE", "mAOE")


def result_to_json(result: EvalResult) -> dict[str, Any]:
    """The JSON contract as a plain dict (floats, None for classes not evaluated)."""
    classes: dict[str, Any] = {}
    for name in CLASS_NAMES:
        m = result.classes.get(name)
        classes[name] = None if m is None else {"AP": m.ap, "ATE": m.ate, "ASE": m.ase, "AOE": m.aoe}
    return {
        "NDS": result.nds,
        "mAP": result.map,
        "mATE": result.mate,
        "mASE": result.mase,
        "mAOE": result.maoe,
        "classes": classes,
        "bins": {label: {name: aps.get(name) for name in CLASS_NAMES} for label, aps in result.bins.items()},
        "zod_devkit_summary": dict(result.devkit_summary),
    }


def write_json(path: str | os.PathLike[str], result: EvalResult) -> None:
    """Write the JSON contract atomically (temp file in the same folder, then rename)."""
    write_text_atomic(path, json.dumps(result_to_json(result), indent=2) + "\n")


def format_report(result: EvalResult) -> str:
    """The text report: summary + per-class AP (Table 3), per-class errors, AP per range bin (Table 4)."""
    cfg = result.settings
    lines = [
        f"ZOD / nuScenes-style detection metrics: {result.num_frames} frames, "
        f"range (0, {cfg.max_range:g}] m, match on BEV centre distance "
        f"{'/'.join(format(t, 'g') for t in cfg.dist_ths)} m, TP errors at {cfg.dist_th_tp:g} m",
        "",
    ]
    head = ["NDS", "mATE", "mASE", "mAOE", "mAP"] + [f"AP {name}" for name in CLASS_NAMES]  # the classes' own names
    row: list[float | None] = [result.nds, result.mate, result.mase, result.maoe, result.map]
    row += [None if (m := result.classes[n]) is None else m.ap for n in CLASS_NAMES]
    lines += _table(head, [row])
    lines += ["", f"Per class (errors at {cfg.dist_th_tp:g} m; counts in range):"]
    per_class: list[list[str | float | None]] = []
    for name in CLASS_NAMES:
        m = result.classes[name]
        if m is None:
            per_class.append([name, None, None, None, None, 0, None, None])
        else:
            per_class.append([name, m.ap, m.ate, m.ase, m.aoe, m.num_gt, m.num_pred, m.num_ignore])
    lines += _table(["class", "AP", "ATE (m)", "ASE", "AOE (rad)", "GT", "pred", "ignore"], per_class)
    lines += ["", "AP per BEV range bin:"]
    bin_labels = list(result.bins)
    bin_head = ["class"] + [_bin_title(label) for label in bin_labels]
    lines += _table(bin_head, [[name] + [result.bins[b].get(name) for b in bin_labels] for name in CLASS_NAMES])
    dk = result.devkit_summary
    lines += [
        "",
        f"Summary over the {len(result.evaluated_classes)} evaluated class(es). The ZOD devkit's own summary "
        f"divides TP errors over its 27 class names: NDS {dk['NDS']:.3f}, mATE {dk['mATE']:.3f}, "
        f"mASE {dk['mASE']:.3f}, mAOE {dk['mAOE']:.3f} (see docs/evaluation.md).",
    ]
    return "\n".join(lines)


def _bin_title(label: str) -> str:
    lo, hi = label.split("-")
    return f"[{lo}, {hi})" if hi != "inf" else f"[{lo}, inf)"


def _cell(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.3f}"
    return str(value)


def _table(head: list[str], rows: list[list[Any]]) -> list[str]:
    cells = [head] + [[_cell(v) for v in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(head))]
    out = []
    for k, r in enumerate(cells):
        first = r[0].ljust(widths[0])
        rest = [c.rjust(w) for c, w in zip(r[1:], widths[1:], strict=True)]
        out.append("  ".join([first, *rest]).rstrip())
        if k == 0:
            out.append("  ".join("-" * w for w in widths))
    return out
