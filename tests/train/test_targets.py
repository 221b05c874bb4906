"""Target assignment on the head grid against a brute-force shapely oracle, and a decode round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from shapely.geometry import Point, Polygon

from tp_plugin.data.types import CLASS_NAMES, BevGrid, Boxes
from tp_plugin.postprocess.decode import decode_head_maps
from tp_plugin.postprocess.rotated_iou import bev_boxes, box_corners
from tp_plugin.train.targets import HeadTargets, assign_targets, class_cell_counts

# Non-square, offset grid (30 x 20 cells of 0.8 m) so that swapping x and y or dropping x_min fails.
GRID = BevGrid(x_range=(-4.0, 20.0), y_range=(-6.0, 10.0), cell_size=0.8)
SIZES = {0: (4.5, 1.9, 1.6), 1: (1.8, 0.7, 1.5), 2: (0.6, 0.6, 1.7)}  # Vehicle, VulnerableVehicle, Pedestrian


def random_boxes(rng: np.random.Generator, n: int, margin: float = 2.0) -> Boxes:
    """n rotated boxes of all classes, some straddling or beyond the grid border by up to `margin` m."""
    label = rng.integers(0, len(CLASS_NAMES), n)
    size = np.array([SIZES[int(k)] for k in label]) * rng.uniform(0.7, 1.5, (n, 1))
    x = rng.uniform(GRID.x_range[0] - margin, GRID.x_range[1] + margin, n)
    y = rng.uniform(GRID.y_range[0] - margin, GRID.y_range[1] + margin, n)
    centre = np.column_stack([x, y, rng.uniform(-1.0, 1.0, n)])
    return Boxes(centre, size, rng.uniform(-np.pi, np.pi, n), label, ignore=rng.random(n) < 0.15)


def oracle(boxes: Boxes, grid: BevGrid, visible: np.ndarray | None) -> tuple[np.ndarray, ...]:
    """The rule cell by cell: shapely covers, the centre cell, nearest centre (first box on ties), masks."""
    shown = np.ones(len(boxes), bool) if visible is None else visible
    polygons = [Polygon(c) for c in box_corners(bev_boxes(boxes))]
    c = grid.cell_size
    centre_cells = [(math.floor((b[0] - grid.x_range[0]) / c), math.floor((b[1] - grid.y_range[0]) / c))
                    for b in boxes.center]
    labels = np.zeros((grid.nx, grid.ny), np.int64)
    owner = np.full((grid.nx, grid.ny), -1)
    valid = np.ones((grid.nx, grid.ny), bool)
    for i in range(grid.nx):
        for j in range(grid.ny):
            x, y = grid.x_range[0] + (i + 0.5) * c, grid.y_range[0] + (j + 0.5) * c
            point, best, masked = Point(x, y), math.inf, False
            for k, poly in enumerate(polygons):
                if not (poly.covers(point) or centre_cells[k] == (i, j)):
                    continue
                if boxes.ignore[k] or not shown[k]:
                    masked = True
                    continue
                d = (boxes.center[k, 0] - x) ** 2 + (boxes.center[k, 1] - y) ** 2
                if d < best:
                    best, owner[i, j] = d, k
            if owner[i, j] >= 0:
                labels[i, j] = boxes.label[owner[i, j]] + 1
            valid[i, j] = owner[i, j] >= 0 or not masked
    return labels, owner, valid


def expected_box_targets(boxes: Boxes, grid: BevGrid, owner: np.ndarray) -> np.ndarray:
    out = np.zeros((8, grid.nx, grid.ny))
    c = grid.cell_size
    for i, j in zip(*np.nonzero(owner >= 0), strict=True):
        k = owner[i, j]
        cx, cy, cz = boxes.center[k]
        out[:, i, j] = (cx - (grid.x_range[0] + (i + 0.5) * c), cy - (grid.y_range[0] + (j + 0.5) * c), cz,
                        *boxes.size[k], math.sin(boxes.yaw[k]), math.cos(boxes.yaw[k]))
    return out


def check_against_oracle(targets: HeadTargets, b: int, boxes: Boxes, grid: BevGrid,
                         visible: np.ndarray | None = None) -> None:
    labels, owner, valid = oracle(boxes, grid, visible)
    np.testing.assert_array_equal(targets.labels[b].numpy(), labels)
    np.testing.assert_array_equal(targets.positive[b].numpy(), owner >= 0)
    np.testing.assert_array_equal(targets.valid[b].numpy(), valid)
    np.testing.assert_allclose(targets.box[b].numpy(), expected_box_targets(boxes, grid, owner), atol=1e-6)


def test_random_frames_match_the_oracle() -> None:
    rng = np.random.default_rng(7)
    frames = [random_boxes(rng, n) for n in (12, 25, 1, 0)]
    visible = [rng.random(len(f)) > 0.2 for f in frames[:2]] + [None, None]
    targets = assign_targets(frames, GRID, visible)
    assert targets.labels.shape == (4, GRID.nx, GRID.ny) and targets.labels.dtype == torch.int64
    assert targets.box.shape == (4, 8, GRID.nx, GRID.ny) and targets.box.dtype == torch.float32
    assert targets.positive.dtype == torch.bool and targets.valid.dtype == torch.bool
    for b, frame in enumerate(frames):
        check_against_oracle(targets, b, frame, GRID, visible[b])
    assert targets.positive[:2].sum() > 20 and (~targets.valid[:2]).sum() > 0  # the cases were exercised
    assert not targets.positive[3].any() and targets.valid[3].all()


def test_overlapping_boxes_split_cells_by_nearest_centre() -> None:
    boxes = Boxes([[5.0, 2.1, 0.0], [7.3, 2.4, 0.0], [6.1, 1.7, 0.0]], [[4.5, 2.0, 1.5], [4.5, 2.0, 1.5],
                  [1.8, 0.8, 1.5]], [0.3, -0.4, 1.2], [0, 0, 1])
    targets = assign_targets([boxes], GRID)
    check_against_oracle(targets, 0, boxes, GRID)
    _, owner, _ = oracle(boxes, GRID, None)
    assert set(np.unique(owner[owner >= 0])) == {0, 1, 2}


def test_border_and_out_of_range_boxes() -> None:
    x0, x1 = GRID.x_range
    y0, y1 = GRID.y_range
    boxes = Boxes(
        [[x0 + 0.3, 0.5, 0.0], [x1 - 0.2, y1 - 0.1, 0.0], [x0 - 1.5, 2.0, 0.0], [5.0, y0 - 0.9, 0.0],
         [x1 + 5.0, 0.0, 0.0], [5.0, y1 + 4.0, 0.0]],
        [[4.5, 1.9, 1.5]] * 6, [0.7, -2.0, 0.1, 1.4, 0.0, 0.5], [0, 0, 0, 0, 0, 0])
    targets = assign_targets([boxes], GRID)
    check_against_oracle(targets, 0, boxes, GRID)
    _, owner, _ = oracle(boxes, GRID, None)
    assert {0, 1, 2, 3} <= set(np.unique(owner)) and not {4, 5} & set(np.unique(owner))  # partly in / wholly out


def test_pedestrian_smaller_than_a_cell_gets_its_centre_cell() -> None:
    # 0.3 m pedestrian near a cell corner: no cell centre lies inside it, the centre cell is positive.
    c = GRID.cell_size
    cx, cy = GRID.x_range[0] + 10 * c + 0.05, GRID.y_range[0] + 7 * c + 0.75
    boxes = Boxes([[cx, cy, 0.9]], [[0.3, 0.3, 1.7]], [0.4], [2])
    targets = assign_targets([boxes], GRID)
    assert targets.positive.sum() == 1 and targets.positive[0, 10, 7]
    assert targets.labels[0, 10, 7] == 1 + CLASS_NAMES.index("Pedestrian")
    check_against_oracle(targets, 0, boxes, GRID)


def test_ignored_and_invisible_boxes_mask_their_cells_unless_claimed() -> None:
    boxes = Boxes([[5.0, 2.0, 0.0], [6.0, 2.2, 0.0], [12.0, -3.0, 0.0], [15.0, 6.0, 0.0]],
                  [[4.5, 2.0, 1.5], [4.5, 2.0, 1.5], [1.8, 0.7, 1.5], [0.4, 0.4, 1.7]],
                  [0.0, 0.2, 1.0, 0.0], [0, 0, 1, 2], ignore=[False, True, False, False])
    visible = np.array([True, True, False, True])
    targets = assign_targets([boxes], GRID, [visible])
    check_against_oracle(targets, 0, boxes, GRID, visible)
    _, owner, _ = oracle(boxes, GRID, visible)
    assert set(np.unique(owner[owner >= 0])) == {0, 3}
    masked = ~targets.valid[0]
    assert masked.any() and not (masked & targets.positive[0]).any()
    assert (targets.labels[0][masked] == 0).all() and (targets.box[0][:, masked] == 0).all()


def test_class_cell_counts_count_valid_cells_per_label() -> None:
    rng = np.random.default_rng(3)
    targets = assign_targets([random_boxes(rng, 15), random_boxes(rng, 10)], GRID)
    counts = class_cell_counts(targets)
    assert counts.shape == (1 + len(CLASS_NAMES),) and counts.sum() == targets.valid.sum()
    for label in range(1 + len(CLASS_NAMES)):
        assert counts[label] == ((targets.labels == label) & targets.valid).sum()


def test_decode_round_trip_gives_the_boxes_back() -> None:
    rng = np.random.default_rng(11)
    boxes = random_boxes(rng, 20, margin=0.0)
    boxes.ignore[:] = False
    targets = assign_targets([boxes], GRID)
    logits = torch.zeros(1, 1 + len(CLASS_NAMES), GRID.nx, GRID.ny)
    logits[:, 0] = 10.0
    onehot = torch.nn.functional.one_hot(targets.labels, 1 + len(CLASS_NAMES)).permute(0, 3, 1, 2).float()
    logits = torch.where(targets.positive[:, None], 20.0 * onehot, logits)
    decoded = decode_head_maps(logits, targets.box, GRID, score_threshold=0.5)[0]
    assert len(decoded) == targets.positive.sum()
    _, owner, _ = oracle(boxes, GRID, None)
    cells = np.stack(np.nonzero(owner >= 0), axis=1)  # decode order: row-major over (i, j)
    want = boxes.select(owner[cells[:, 0], cells[:, 1]])
    np.testing.assert_allclose(decoded.center, want.center, atol=1e-5)
    np.testing.assert_allclose(decoded.size, want.size, atol=1e-5)
    yaw_err = np.angle(np.exp(1j * (decoded.yaw - want.yaw)))
    np.testing.assert_allclose(yaw_err, 0.0, atol=1e-5)
    np.testing.assert_array_equal(decoded.label, want.label)


@pytest.mark.parametrize(("boxes", "visible", "message"), [
    ([Boxes([[1.0, 1.0, 0.0]], [[1.0, 1.0, 1.0]], [0.0], [3])], None, "class ids"),
    ([Boxes([[np.nan, 1.0, 0.0]], [[1.0, 1.0, 1.0]], [0.0], [0])], None, "finite"),
    ([Boxes([[1.0, 1.0, 0.0]], [[-1.0, 1.0, 1.0]], [0.0], [0])], None, "sizes"),
    ([Boxes.empty()], [None, None], "batch items"),
    ([Boxes([[1.0, 1.0, 0.0]], [[1.0, 1.0, 1.0]], [0.0], [0])], [np.array([True, False])], "1 boxes"),
    ([], None, "at least one"),
])
def test_bad_inputs_give_one_line_errors(boxes: list[Boxes], visible: list | None, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        assign_targets(boxes, GRID, visible)
