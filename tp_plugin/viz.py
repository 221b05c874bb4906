"""Bird's-eye-view pictures: points of a keyframe and its past scans, boxes with heading arrows, range rings.

matplotlib (the `viz` extra) is imported only inside the functions that draw. Points are rasterized
with numpy (a cell per pixel, coloured by the highest point's height or by the newest scan's age)
and the PNG is written atomically (temp file in the same folder, then os.replace).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from .atomic import write_bytes_atomic
from .data.transforms import relative_transform, transform_points
from .data.types import CLASS_NAMES, Boxes, Frame, Scan
from .postprocess import rotated_iou

CLASS_COLORS: dict[str, str] = {"Vehicle": "#1f57d6", "VulnerableVehicle": "#d62728", "Pedestrian": "#1e9e3a"}
"""As in the paper's figure: vehicles blue, vulnerable vehicles (cyclists) red, pedestrians green."""

ColorBy = Literal["height", "age"]
BoxColors = Literal["class", "source"]
SOURCE_COLORS: dict[str, str] = {"ground truth": "#1a9641", "prediction": "#e6007e"}
"""Box colours by source (render_bev box_colors="source"): green ground truth, magenta predictions."""
AGE_COLORS = ("#000000", "#8c8c8c")
"""Point colours by scan age (--color age): the keyframe black, the oldest scan mid grey, which keeps a 3.4:1
contrast with the white background (a ramp to white would draw the oldest scan white on white)."""
MAX_RASTER_CELLS = 4000
"""Raster cells along the longer side of the view, at most (the figure is about 1,500 pixels wide)."""
MAX_RINGS = 20


def box_corners(boxes: Boxes) -> np.ndarray:
    """(M, 5, 2) closed BEV outlines: front-left, front-right, rear-right, rear-left, front-left."""
    corners = rotated_iou.box_corners(rotated_iou.bev_boxes(boxes))  # front-left, then counter-clockwise
    return corners[:, [0, 3, 2, 1, 0]]


def bev_raster(key: Scan, past: Sequence[Scan], x_range: tuple[float, float], y_range: tuple[float, float],
               resolution: float, color_by: ColorBy) -> np.ndarray:
    """(ny, nx) image, row 0 at y_min: the highest z per cell, or the newest scan age (0 = keyframe)
    per cell; NaN where no point falls. Past scans are moved into the keyframe's ego frame."""
    nx = max(1, int(np.ceil((x_range[1] - x_range[0]) / resolution)))
    ny = max(1, int(np.ceil((y_range[1] - y_range[0]) / resolution)))
    fill = -np.inf if color_by == "height" else np.inf
    image = np.full(ny * nx, fill)
    for age, scan in enumerate([key, *past]):
        pts = scan.points if age == 0 else transform_points(scan.points, relative_transform(key.pose, scan.pose))
        i = np.floor((pts[:, 0] - x_range[0]) / resolution).astype(np.int64)
        j = np.floor((pts[:, 1] - y_range[0]) / resolution).astype(np.int64)
        ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        flat = j[ok] * nx + i[ok]
        if color_by == "height":
            np.maximum.at(image, flat, pts[ok, 2].astype(np.float64))
        else:
            np.minimum.at(image, flat, float(age))
    image[~np.isfinite(image)] = np.nan
    return image.reshape(ny, nx)


def render_bev(
    out: str | os.PathLike[str],
    key: Scan,
    past: Sequence[Scan] = (),
    gt: Boxes | None = None,
    pred: Boxes | None = None,
    *,
    color_by: ColorBy = "height",
    x_range: tuple[float, float] = (-10.0, 120.0),
    y_range: tuple[float, float] = (-40.0, 40.0),
    resolution: float = 0.2,
    ring_step: float = 25.0,
    min_score: float = 0.0,
    title: str | None = None,
    box_colors: BoxColors = "class",
) -> Path:
    """Draw a BEV PNG of `key` (and `past`, newest first) with ground-truth and predicted boxes.

    box_colors "class": one colour per class (ground truth solid, predictions dashed); "source":
    ground truth green and predictions magenta, whatever the class.
    """
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LinearSegmentedColormap
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    if color_by not in ("height", "age"):
        raise ValueError(f"color_by must be 'height' or 'age', got {color_by!r}")
    if box_colors not in ("class", "source"):
        raise ValueError(f"box_colors must be 'class' or 'source', got {box_colors!r}")
    finite = bool(np.isfinite([*x_range, *y_range, resolution]).all())
    if not (finite and x_range[0] < x_range[1] and y_range[0] < y_range[1] and resolution > 0):
        raise ValueError(f"bad view: x_range {x_range}, y_range {y_range}, resolution {resolution}")
    extent = max(x_range[1] - x_range[0], y_range[1] - y_range[0])
    resolution = max(resolution, extent / MAX_RASTER_CELLS)  # a huge view gets coarser cells, not huge memory
    image = bev_raster(key, past, x_range, y_range, resolution, color_by)
    width = 12.0
    aspect = (y_range[1] - y_range[0]) / (x_range[1] - x_range[0])
    height = width * min(max(aspect, 0.1), 4.0) + 0.9  # a very thin view keeps a sane figure size
    fig = Figure(figsize=(width + 1.6, height), dpi=110)
    ax = fig.add_axes((0.06, 0.07, 0.80, 0.86))
    if color_by == "height":
        cmap = LinearSegmentedColormap.from_list("bev_height", ["#cfcfcf", "#8a8a8a", "#3a3a3a", "#000000"])
        vmin, vmax, label = -0.2, 3.0, "height above ground (m)"
    else:
        cmap = LinearSegmentedColormap.from_list("bev_age", list(AGE_COLORS))
        vmin, vmax, label = 0.0, float(max(len(past), 1)), "scan age (scans before key)"
    shown = ax.imshow(image, origin="lower", extent=(*x_range, *y_range), cmap=cmap, vmin=vmin, vmax=vmax,
                      interpolation="nearest", aspect="equal")
    ax.set_facecolor("white")
    cax = fig.add_axes((0.875, 0.2, 0.015, 0.6))
    fig.colorbar(shown, cax=cax, label=label)
    _range_rings(ax, x_range, y_range, ring_step)
    handles = []
    for boxes, style, name in ((gt, "-", "ground truth"), (pred, "--", "prediction")):
        if boxes is None or not len(boxes):
            continue
        keep = np.ones(len(boxes), bool) if boxes.score is None else boxes.score >= min_score
        boxes = boxes.select(keep)
        corners = box_corners(boxes)
        for k, cls in enumerate(CLASS_NAMES):
            sel = boxes.label == k
            if not sel.any():
                continue
            ignored = boxes.ignore[sel] if boxes.score is None else np.zeros(int(sel.sum()), bool)
            color = CLASS_COLORS[cls] if box_colors == "class" else SOURCE_COLORS[name]
            for mask, ls, alpha in ((~ignored, style, 1.0), (ignored, ":", 0.55)):
                if mask.any():
                    ax.add_collection(LineCollection(corners[sel][mask], colors=color,
                                                     linestyles=ls, linewidths=1.1, alpha=alpha))
            b = boxes.select(sel)
            reach = b.size[:, 0] / 2 + 1.0
            ax.quiver(b.center[:, 0], b.center[:, 1], np.cos(b.yaw) * reach, np.sin(b.yaw) * reach,
                      color=color, angles="xy", scale_units="xy", scale=1.0, width=0.0016,
                      headwidth=4, headlength=4, alpha=0.9)
        source_color = "black" if box_colors == "class" else SOURCE_COLORS[name]
        handles.append(Line2D([], [], color=source_color, ls=style, lw=1.6, label=name))
    if box_colors == "class":
        handles += [Line2D([], [], color=c, lw=3, label=n) for n, c in CLASS_COLORS.items()]
    if gt is not None and gt.ignore.any():
        handles.append(Line2D([], [], color="grey", ls=":", lw=1.1, label="ignored"))
    ax.legend(handles=handles, loc="upper left", fontsize=8, framealpha=0.85)
    ax.set_xlim(*x_range)
    ax.set_ylim(*y_range)
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    n_points = len(key.points) + sum(len(s.points) for s in past)
    ax.set_title(title or f"keyframe + {len(past)} past scans, {n_points} points", fontsize=10)
    return _save_png(fig, Path(out))


def render_frame(out: str | os.PathLike[str], frame: Frame, pred: Boxes | None = None,
                 num_past: int | None = None, **kwargs) -> Path:
    """render_bev of a Frame: its keyframe, past scans (all, or the newest num_past) and boxes."""
    past = frame.past if num_past is None else frame.past[:num_past]
    title = kwargs.pop("title", None) or (
        f"{frame.frame_id}: keyframe + {len(past)} past scans, {len(frame.key.points)} key points, "
        f"{len(frame.boxes)} boxes ({int(frame.boxes.ignore.sum())} ignored)")
    return render_bev(out, frame.key, past, frame.boxes, pred, title=title, **kwargs)


def ring_radii(x_range: tuple[float, float], y_range: tuple[float, float], step: float,
               max_rings: int = MAX_RINGS) -> np.ndarray:
    """Radii (multiples of `step`) of the range rings that cross the view; a wider step (1, 2 or 5
    times a power of ten) when `step` would give more than `max_rings`."""
    if step <= 0:
        return np.zeros(0)
    far = float(np.hypot(max(abs(x_range[0]), abs(x_range[1])), max(abs(y_range[0]), abs(y_range[1]))))
    near = float(np.hypot(max(x_range[0], 0.0, -x_range[1]), max(y_range[0], 0.0, -y_range[1])))
    if (far - near) / step > max_rings:
        wanted = (far - near) / max_rings
        power = 10.0 ** np.floor(np.log10(wanted))
        step = float(next(m * power for m in (1, 2, 5, 10) if m * power >= wanted))
    first = max(np.ceil(near / step), 1.0) * step
    return np.arange(first, far + 1e-9 * far, step)


def _range_rings(ax, x_range, y_range, step: float) -> None:
    theta = np.linspace(0, 2 * np.pi, 361)
    for r in ring_radii(x_range, y_range, step):
        ax.plot(r * np.cos(theta), r * np.sin(theta), color="#888888", lw=0.6, ls="-", alpha=0.5, zorder=0.5)
        # Label where the ring leaves the view on the +y side, or on the x axis.
        a = np.deg2rad(20.0)
        x, y = r * np.cos(a), r * np.sin(a)
        if x_range[0] < x < x_range[1] and y_range[0] < y < y_range[1]:
            ax.text(x, y, f"{r:g} m", fontsize=7, color="#555555", ha="center", va="center")


def _save_png(fig, out: Path) -> Path:
    """Render, quantize to a 256-colour palette (small files), write atomically."""
    import io

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from PIL import Image

    if out.parent and not out.parent.is_dir():
        raise FileNotFoundError(f"output folder {out.parent} does not exist")
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", facecolor="white")
    img = Image.open(io.BytesIO(buf.getvalue())).convert("RGB").quantize(colors=256, method=Image.Quantize.FASTOCTREE)
    png = io.BytesIO()
    img.save(png, format="PNG", optimize=True)
    return write_bytes_atomic(out, png.getvalue())
