"""The eval table names the classes as the data does; `--color age` keeps the oldest scan visible on white."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tp_plugin.data.types import CLASS_NAMES, Boxes, Scan


def test_eval_table_header_uses_the_class_names() -> None:
    from tp_plugin.eval.metrics import evaluate
    from tp_plugin.eval.report import format_report

    centre = np.array([[10.0, 0.0, 0.0], [20.0, 5.0, 0.0], [30.0, -5.0, 0.0]])
    size, yaw, label = np.full((3, 3), 2.0), np.zeros(3), np.arange(3)
    gt = {"f": Boxes(centre, size, yaw, label)}
    pred = {"f": Boxes(centre, size, yaw, label, score=np.ones(3))}
    header = format_report(evaluate(gt, pred)).splitlines()[2].split("  ")
    assert [h.strip() for h in header if h.startswith("AP ")] == [f"AP {name}" for name in CLASS_NAMES]
    assert "Cyclists" not in format_report(evaluate(gt, pred))


def _contrast_with_white(rgb: np.ndarray) -> float:
    """WCAG contrast ratio of an sRGB colour (0-255) against white."""
    c = rgb[:3] / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    luminance = float(linear @ np.array([0.2126, 0.7152, 0.0722]))
    return 1.05 / (luminance + 0.05)


def _block(x: float, y: float, n: int = 4000, seed: int = 0) -> np.ndarray:
    """A dense 4 x 4 m patch of points at (x, y), 1 m up."""
    rng = np.random.default_rng(seed)
    pts = np.zeros((n, 4), np.float32)
    pts[:, 0], pts[:, 1], pts[:, 2] = rng.uniform(x - 2, x + 2, n), rng.uniform(y - 2, y + 2, n), 1.0
    return pts


@pytest.mark.parametrize("num_past", [1, 10])
def test_age_colours_keep_the_oldest_scan_visible(num_past: int, tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("matplotlib")
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    import tp_plugin.viz as viz

    figures: list[Any] = []
    monkeypatch.setattr(viz, "_save_png", lambda fig, out: figures.append(fig) or out)
    pose = np.eye(4)
    key = Scan(_block(20.0, 0.0), 0.0, pose)
    past = [Scan(np.zeros((0, 4), np.float32), -0.1 * (k + 1), pose) for k in range(num_past)]
    past[-1] = Scan(_block(60.0, 15.0, seed=1), -0.1 * num_past, pose)  # the oldest scan, somewhere else
    viz.render_bev(tmp_path / "age.png", key, past, color_by="age", x_range=(0.0, 100.0), y_range=(-30.0, 30.0))
    fig = figures[0]
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    pixels = np.asarray(canvas.buffer_rgba())
    ax = fig.axes[0]

    def colour(x: float, y: float) -> np.ndarray:
        col, row = ax.transData.transform((x, y))
        return pixels[pixels.shape[0] - round(float(row)), round(float(col))].astype(float)

    oldest, newest = colour(60.0, 15.0), colour(20.0, 0.0)
    assert _contrast_with_white(oldest) >= 3.0, oldest
    assert _contrast_with_white(newest) > _contrast_with_white(oldest)  # still ordered: newest darkest
