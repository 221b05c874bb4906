"""Decoding head maps: known boxes encoded into maps come back exactly; thresholds; the pipeline."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tp_plugin.data.types import CLASS_NAMES, BevGrid, Boxes
from tp_plugin.postprocess.decode import decode_head, decode_head_maps, score_thresholds
from tp_plugin.postprocess.pipeline import PostprocessConfig, postprocess

# A non-square head grid (40 x 20 cells of 1 m) so that swapping H (x) and W (y) cannot pass.
HEAD_GRID = BevGrid(x_range=(0.0, 40.0), y_range=(-10.0, 10.0), cell_size=0.5).downsampled(2)


def random_boxes(rng: np.random.Generator, n: int, grid: BevGrid) -> tuple[Boxes, np.ndarray, np.ndarray]:
    """n boxes in distinct cells of the grid; returns the boxes and their cell indices."""
    flat = rng.choice(grid.nx * grid.ny, n, replace=False)
    ii, jj = np.divmod(flat, grid.ny)
    c = grid.cell_size
    x = grid.x_range[0] + (ii + 0.5) * c + rng.uniform(-c / 2, c / 2, n)
    y = grid.y_range[0] + (jj + 0.5) * c + rng.uniform(-c / 2, c / 2, n)
    centre = np.column_stack([x, y, rng.uniform(-1, 2, n)])
    size = rng.uniform(0.3, 6.0, (n, 3))
    yaw = rng.uniform(-np.pi, np.pi, n)
    return Boxes(centre, size, yaw, rng.integers(0, len(CLASS_NAMES), n)), ii, jj


def encode(boxes: Boxes, ii: np.ndarray, jj: np.ndarray, grid: BevGrid,
           logit: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Head maps (1, 4, H, W), (1, 8, H, W) holding the boxes, independently of the decoder."""
    cls = np.zeros((1, 1 + len(CLASS_NAMES), grid.nx, grid.ny), dtype=np.float32)
    cls[0, 0] = 4.0  # background everywhere else
    box = np.zeros((1, 8, grid.nx, grid.ny), dtype=np.float32)
    c = grid.cell_size
    for k in range(len(boxes)):
        i, j = ii[k], jj[k]
        cls[0, :, i, j] = 0.0
        cls[0, 1 + boxes.label[k], i, j] = logit[k]
        box[0, 0, i, j] = boxes.center[k, 0] - (grid.x_range[0] + (i + 0.5) * c)
        box[0, 1, i, j] = boxes.center[k, 1] - (grid.y_range[0] + (j + 0.5) * c)
        box[0, 2, i, j] = boxes.center[k, 2]
        box[0, 3:6, i, j] = boxes.size[k]
        box[0, 6, i, j] = 2.5 * np.sin(boxes.yaw[k])  # any positive scale: atan2 undoes it
        box[0, 7, i, j] = 2.5 * np.cos(boxes.yaw[k])
    return torch.from_numpy(cls), torch.from_numpy(box)


def softmax_np(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max())
    return e / e.sum()


def sort_by_cell(boxes: Boxes) -> Boxes:
    return boxes.select(np.lexsort((boxes.center[:, 1], boxes.center[:, 0])))


def test_round_trip_of_known_boxes() -> None:
    rng = np.random.default_rng(0)
    truth, ii, jj = random_boxes(rng, 25, HEAD_GRID)
    cls, box = encode(truth, ii, jj, HEAD_GRID, np.full(25, 8.0))
    (out,) = decode_head_maps(cls, box, HEAD_GRID, score_threshold=0.5)
    assert len(out) == 25
    out, truth = sort_by_cell(out), sort_by_cell(truth)
    np.testing.assert_allclose(out.center, truth.center, atol=1e-5)
    np.testing.assert_allclose(out.size, truth.size, atol=1e-5)
    np.testing.assert_allclose(np.angle(np.exp(1j * (out.yaw - truth.yaw))), 0.0, atol=1e-5)
    np.testing.assert_array_equal(out.label, truth.label)
    expected_score = softmax_np(np.array([0.0, 0.0, 0.0, 8.0]))[-1]
    np.testing.assert_allclose(out.score, expected_score, rtol=1e-5)
    assert out.center.dtype == np.float64 and out.label.dtype == np.int64


def test_per_class_thresholds_and_batch() -> None:
    rng = np.random.default_rng(1)
    truth, ii, jj = random_boxes(rng, 40, HEAD_GRID)
    logits = rng.uniform(-1.0, 6.0, 40)
    cls, box = encode(truth, ii, jj, HEAD_GRID, logits)
    cls2, box2 = encode(truth.select(np.arange(5)), ii[:5], jj[:5], HEAD_GRID, logits[:5])
    thresholds = (0.9, 0.5, 0.7)
    out = decode_head_maps(torch.cat([cls, cls2]), torch.cat([box, box2]), HEAD_GRID, thresholds)
    assert len(out) == 2
    for item, n in zip(out, (40, 5), strict=True):
        probs = np.array([softmax_np(np.array([0.0, 0.0, 0.0, v]))[-1] for v in logits[:n]])
        expected = probs >= np.array(thresholds)[truth.label[:n]]
        assert len(item) == expected.sum()
        np.testing.assert_allclose(np.sort(item.score), np.sort(probs[expected]), rtol=1e-5)


def test_max_candidates_keeps_the_best_cells_and_numpy_input() -> None:
    rng = np.random.default_rng(2)
    truth, ii, jj = random_boxes(rng, 30, HEAD_GRID)
    cls, box = encode(truth, ii, jj, HEAD_GRID, np.linspace(1.0, 9.0, 30))
    (top,) = decode_head_maps(cls.numpy(), box.numpy(), HEAD_GRID, 0.0, max_candidates=4)
    (full,) = decode_head_maps(cls, box, HEAD_GRID, 0.0)
    assert len(full) == HEAD_GRID.nx * HEAD_GRID.ny  # threshold 0 keeps every cell
    np.testing.assert_allclose(np.sort(top.score), np.sort(full.score)[-4:], rtol=1e-6)


def test_zero_sizes_are_raised_to_min_size() -> None:
    grid = BevGrid(x_range=(0.0, 4.0), y_range=(-2.0, 2.0), cell_size=1.0)
    cls = torch.zeros(1, 4, 4, 4)
    cls[:, 1] = 9.0
    (out,) = decode_head_maps(cls, torch.zeros(1, 8, 4, 4), grid, 0.5, min_size=0.05)
    assert len(out) == 16 and np.all(out.size == 0.05)
    np.testing.assert_allclose(np.sort(np.unique(out.center[:, 0])), [0.5, 1.5, 2.5, 3.5])


def test_shape_and_threshold_errors() -> None:
    cls, box = torch.zeros(1, 4, 40, 20), torch.zeros(1, 8, 40, 20)
    with pytest.raises(ValueError, match="H=x, W=y"):
        decode_head_maps(cls.transpose(2, 3), box.transpose(2, 3), HEAD_GRID)
    with pytest.raises(ValueError, match="needs 4 channels"):
        decode_head_maps(torch.zeros(1, 3, 40, 20), box, HEAD_GRID)
    with pytest.raises(ValueError, match="8 channels"):
        decode_head_maps(cls, torch.zeros(1, 7, 40, 20), HEAD_GRID)
    with pytest.raises(ValueError, match="disagree"):
        decode_head_maps(cls, torch.zeros(2, 8, 40, 20), HEAD_GRID)
    with pytest.raises(ValueError, match="1 or 3 score thresholds"):
        score_thresholds((0.1, 0.2))
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        score_thresholds(1.5)
    with pytest.raises(ValueError, match="score thresholds"):
        PostprocessConfig(score_threshold=(0.1, 0.2))


def test_pipeline_suppresses_duplicates_in_neighbouring_cells() -> None:
    grid = HEAD_GRID
    truth = Boxes(np.array([[10.2, 0.3, 0.5], [30.0, -5.0, 0.4]]), np.array([[4.5, 1.9, 1.6], [0.8, 0.7, 1.8]]),
                  np.array([0.4, -2.0]), np.array([0, 2]))
    cls = torch.zeros(1, 4, grid.nx, grid.ny)
    cls[:, 0] = 5.0
    box = torch.zeros(1, 8, grid.nx, grid.ny)
    c = grid.cell_size
    for k in range(2):
        i0 = int((truth.center[k, 0] - grid.x_range[0]) // c)
        j0 = int((truth.center[k, 1] - grid.y_range[0]) // c)
        for di, dj, logit in ((0, 0, 9.0), (1, 0, 8.0), (0, 1, 7.5), (-1, 0, 7.0)):
            i, j = i0 + di, j0 + dj
            cls[0, :, i, j] = 0.0
            cls[0, 1 + truth.label[k], i, j] = logit
            box[0, 0, i, j] = truth.center[k, 0] - (grid.x_range[0] + (i + 0.5) * c) + 0.05 * di
            box[0, 1, i, j] = truth.center[k, 1] - (grid.y_range[0] + (j + 0.5) * c) + 0.05 * dj
            box[0, 2, i, j] = truth.center[k, 2]
            box[0, 3:6, i, j] = torch.tensor(truth.size[k])
            box[0, 6, i, j] = float(np.sin(truth.yaw[k]))
            box[0, 7, i, j] = float(np.cos(truth.yaw[k]))
    (out,) = postprocess(cls, box, grid, PostprocessConfig(score_threshold=0.5, iou_threshold=0.2))
    assert len(out) == 2  # 8 candidates, one per object survives
    out = sort_by_cell(out)
    np.testing.assert_allclose(out.center, truth.center, atol=1e-5)
    np.testing.assert_array_equal(out.label, truth.label)

    head = SimpleNamespace(cls_logits=cls, box=box)  # any object with these attributes works
    assert len(decode_head(head, grid, 0.5)[0]) == 8


def test_decode_equals_torch_softmax_on_random_maps_and_tensors() -> None:
    """The numpy decode against torch.softmax (float32) and its max over the classes: the same cells, labels and
    scores (within the float32 rounding of two exp implementations), for numpy maps and torch tensors alike."""
    rng = np.random.default_rng(11)
    logits = rng.normal(0.0, 3.0, (2, 4, HEAD_GRID.nx, HEAD_GRID.ny)).astype(np.float32)
    box = rng.normal(0.0, 1.0, (2, 8, HEAD_GRID.nx, HEAD_GRID.ny)).astype(np.float32)
    box[:, :2] = 0.0  # every box at its cell's centre, so that the cell can be read back
    probs = torch.softmax(torch.from_numpy(logits), dim=1)[:, 1:].numpy()
    top2 = np.sort(probs, axis=1)[:, -2:]
    c = HEAD_GRID.cell_size
    for maps in ((logits, box), (torch.from_numpy(logits).requires_grad_(), torch.from_numpy(box))):
        out = decode_head_maps(*maps, HEAD_GRID, score_threshold=0.3)
        assert len(out) == 2
        for b, boxes in enumerate(out):
            score, label = probs[b].max(axis=0), probs[b].argmax(axis=0)
            ii = np.floor((boxes.center[:, 0] - HEAD_GRID.x_range[0]) / c).astype(int)
            jj = np.floor((boxes.center[:, 1] - HEAD_GRID.y_range[0]) / c).astype(int)
            decoded = set(zip(ii.tolist(), jj.tolist(), strict=True))
            sure = np.abs(score - 0.3) > 1e-6  # cells on the threshold within rounding may go either way
            expected = set(zip(*(a.tolist() for a in np.nonzero((score >= 0.3) & sure)), strict=True))
            assert expected <= decoded <= expected | set(zip(*(a.tolist() for a in np.nonzero(~sure)), strict=True))
            assert 50 < len(expected) < HEAD_GRID.nx * HEAD_GRID.ny
            np.testing.assert_allclose(boxes.score, score[ii, jj], rtol=1e-6, atol=0)
            clear = (top2[b, 1] - top2[b, 0])[ii, jj] > 1e-6  # no tie within rounding between the best two
            np.testing.assert_array_equal(boxes.label[clear], label[ii, jj][clear])
