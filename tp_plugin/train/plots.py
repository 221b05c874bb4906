"""The loss-curve picture of a run: training loss (and its terms) and val NDS / mAP against the step."""

from __future__ import annotations

import io
import json
from pathlib import Path

from tp_plugin.atomic import write_bytes_atomic


def read_metrics(path: Path) -> tuple[list[dict], list[dict]]:
    """(train records, eval records) of a run's metrics.jsonl."""
    train: list[dict] = []
    evals: list[dict] = []
    if path.is_file():
        for line in path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                (evals if rec.get("kind") == "eval" else train).append(rec)
    return train, evals


def plot_run(metrics: Path, out: Path) -> str | None:
    """Write the PNG; returns a one-line note instead when matplotlib (the `viz` extra) is missing."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return f"no {out.name}: matplotlib is not installed (pip install 'tp-plugin[viz]')"
    train, evals = read_metrics(metrics)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    if train:
        steps = [r["step"] for r in train]
        ax1.plot(steps, [r["loss_mean"] for r in train], label="total", color="black")
        for key, color in (("cls", "tab:blue"), ("loc", "tab:orange"), ("size", "tab:green"),
                           ("heading", "tab:red"), ("direction", "tab:purple"), ("aux", "tab:gray")):
            ax1.plot(steps, [r[key] for r in train], label=key, color=color, alpha=0.6, linewidth=0.8)
        ax1.set_yscale("log")
    ax1.set_xlabel("step")
    ax1.set_title("training loss")
    ax1.legend(fontsize=7)
    if evals:
        steps = [r["step"] for r in evals]
        ax2.plot(steps, [r["NDS"] for r in evals], "o-", label="NDS")
        ax2.plot(steps, [r["mAP"] for r in evals], "s-", label="mAP")
        vehicle = [(r["classes"].get("Vehicle") or {}).get("AP") for r in evals]
        ax2.plot(steps, [v if v is not None else float("nan") for v in vehicle], "^--", label="AP Vehicle")
    ax2.set_xlabel("step")
    ax2.set_title("val metrics")
    ax2.set_ylim(0, 1)
    ax2.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_bytes_atomic(out, buf.getvalue())
    return None
