"""Agreement with the official ZOD devkit (zod.eval.detection) on randomized cases, to 1e-6.

The devkit is a dev extra (it needs dataclass-wizard<1); CI installs it. It has no distance bins
and no ignore boxes, so bins are compared with the devkit's own accumulate / calc_ap on boxes
filtered by range, and ignore boxes on cases where their effect is known: the result must equal
the devkit's on the ground truth without ignore boxes and the predictions without those on them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import zod.eval.detection as detection  # the ZOD devkit (dev extra)
from pyquaternion import Quaternion
from zod.eval.detection._nuscenes_eval.common.utils import center_distance
from zod.eval.detection._nuscenes_eval.detection.algo import accumulate, calc_ap

from tp_plugin.data.types import CLASS_NAMES, Boxes
from tp_plugin.eval.metrics import EvalSettings, bin_label, evaluate

TOL = 1e-6


def to_eval_boxes(frames: dict[str, Boxes], is_pred: bool, keep=None):
    """The devkit's EvalBoxes, frame by frame in the same order; keep(frame, k) filters boxes."""
    eb = detection.EvalBoxes()
    for frame, b in frames.items():
        boxes = []
        for k in range(len(b)):
            if keep is not None and not keep(frame, k):
                continue
            q = Quaternion(axis=[0.0, 0.0, 1.0], angle=float(b.yaw[k]))
            extra = {"detection_score": float(b.score[k])} if is_pred else {}
            boxes.append(detection.DetectionBox(
                sample_token=frame, translation=tuple(map(float, b.center[k])), size=tuple(map(float, b.size[k])),
                rotation=tuple(q.elements), detection_name=CLASS_NAMES[b.label[k]], **extra))
        eb.add_boxes(frame, boxes)
    return eb


def random_case(seed: int) -> tuple[dict[str, Boxes], dict[str, Boxes]]:
    """Jittered detections of random objects, false positives, tied scores, odd frames."""
    rng = np.random.default_rng(seed)
    gt, pred = {}, {}
    n_frames = int(rng.integers(4, 12))
    class_p = rng.dirichlet(np.ones(3))
    for f in range(n_frames):
        n = int(rng.integers(0, 18))
        r = rng.uniform(1.0, 280.0, n)  # some beyond the 250 m range
        phi = rng.uniform(-np.pi / 2, np.pi / 2, n)
        centre = np.column_stack([r * np.cos(phi), r * np.sin(phi), rng.uniform(-1, 2, n)])
        size = rng.uniform(0.4, 6.0, (n, 3))
        yaw = rng.uniform(-np.pi, np.pi, n)
        label = rng.choice(3, n, p=class_p)
        gt[f"{seed}-{f:04d}"] = Boxes(centre, size, yaw, label)
        seen = rng.random(n) < rng.uniform(0.5, 0.95)
        m = int(seen.sum())
        noise = rng.uniform(0.1, 2.5)
        p_centre = centre[seen] + rng.normal(0, noise, (m, 3))
        p_size = size[seen] * rng.uniform(0.6, 1.5, (m, 3))
        p_yaw = yaw[seen] + rng.normal(0, 0.6, m) + np.where(rng.random(m) < 0.1, np.pi, 0.0)
        p_label = np.where(rng.random(m) < 0.1, rng.integers(0, 3, m), label[seen])
        n_fp = int(rng.integers(0, 6))
        fp_r, fp_phi = rng.uniform(1, 260, n_fp), rng.uniform(-1.2, 1.2, n_fp)
        p_centre = np.vstack([p_centre, np.column_stack([fp_r * np.cos(fp_phi), fp_r * np.sin(fp_phi),
                                                         np.zeros(n_fp)])])
        p_size = np.vstack([p_size, rng.uniform(0.4, 6.0, (n_fp, 3))])
        p_yaw = np.concatenate([p_yaw, rng.uniform(-np.pi, np.pi, n_fp)])
        p_label = np.concatenate([p_label, rng.integers(0, 3, n_fp)])
        score = rng.uniform(0.01, 1.0, m + n_fp)
        if seed % 2:
            score = np.round(score, 1).clip(0.1, 1.0)  # many equal scores: the tie order matters
        if m + n_fp:
            pred[f"{seed}-{f:04d}"] = Boxes(p_centre, p_size, p_yaw, p_label, score=score)
    # A frame with only predictions (all false positives) and one with only ground truth.
    pred[f"{seed}-extra"] = Boxes(np.array([[20.0, 1.0, 0.0]]), np.array([[4.0, 2.0, 1.5]]), np.array([0.0]),
                                  np.array([0]), score=np.array([0.95]))
    gt[f"{seed}-gt-only"] = Boxes(np.array([[15.0, -3.0, 0.0]]), np.array([[0.7, 0.7, 1.8]]), np.array([1.0]),
                                  np.array([2]))
    return gt, pred


def devkit_bin_ap(gt_eb, pred_eb, name: str, lo: float, hi: float) -> float | None:
    """The devkit's AP on the boxes with lo <= range < hi (and the devkit's 0 < range <= 250)."""
    def filt(eb):
        out = detection.EvalBoxes()
        for token in eb.sample_tokens:
            out.add_boxes(token, [b for b in eb[token] if 0 < b.ego_dist <= 250 and lo <= b.ego_dist < hi])
        return out

    g, p = filt(gt_eb), filt(pred_eb)
    if not any(b.detection_name == name for b in g.all):
        return None
    return float(np.mean([calc_ap(accumulate(g, p, name, center_distance, th), 0.1, 0.1)
                          for th in (0.5, 1.0, 2.0, 4.0)]))


def assert_matches_devkit(result, gt_eb, pred_eb) -> None:
    ref = detection.evaluate_nuscenes_style(gt_eb, pred_eb, verify_coordinate_system=False)
    evaluated = {k.split("/")[0] for k in ref if "/" in k}
    assert set(result.evaluated_classes) == evaluated
    for name in evaluated:
        m = result.classes[name]
        for ours, key in ((m.ap, "mAP"), (m.ate, "mATE"), (m.ase, "mASE"), (m.aoe, "mAOE")):
            assert ours == pytest.approx(ref[f"{name}/{key}"], abs=TOL), (name, key)
    # The devkit's summary (27-class divisor) is reproduced as devkit_summary ...
    for key in ("NDS", "mAP", "mATE", "mASE", "mAOE"):
        assert result.devkit_summary[key] == pytest.approx(ref[key], abs=TOL), key
    # ... while ours averages the devkit's own per-class values over the evaluated classes.
    means = {key: np.mean([ref[f"{n}/{key}"] for n in evaluated]) for key in ("mAP", "mATE", "mASE", "mAOE")}
    assert result.map == pytest.approx(means["mAP"], abs=TOL)
    assert result.mate == pytest.approx(means["mATE"], abs=TOL)
    assert result.mase == pytest.approx(means["mASE"], abs=TOL)
    assert result.maoe == pytest.approx(means["mAOE"], abs=TOL)
    nds = (5 * means["mAP"] + sum(1 - min(1.0, means[k]) for k in ("mATE", "mASE", "mAOE"))) / 8
    assert result.nds == pytest.approx(nds, abs=TOL)
    for lo, hi in result.settings.bins:
        for name in CLASS_NAMES:
            expected = devkit_bin_ap(gt_eb, pred_eb, name, lo, hi)
            got = result.bins[bin_label(lo, hi)][name]
            assert (got is None) == (expected is None), (lo, hi, name)
            if expected is not None:
                assert got == pytest.approx(expected, abs=TOL), (lo, hi, name)


@pytest.mark.parametrize("seed", range(8))
def test_per_class_summary_and_bins_match_devkit(seed: int) -> None:
    gt, pred = random_case(seed)
    result = evaluate(gt, pred)
    assert_matches_devkit(result, to_eval_boxes(gt, False), to_eval_boxes(pred, True))
    assert any(m is not None and 0.05 < m.ap < 0.95 for m in result.classes.values())


@pytest.mark.parametrize("seed", [0, 1])
def test_equal_distances_on_a_lattice_match_devkit(seed: int) -> None:
    """Centres on a 0.5 m lattice and scores in steps of 0.25: equal distances and scores abound,
    so the order in which equidistant ground truth is taken matters."""
    rng = np.random.default_rng(100 + seed)
    gt, pred = {}, {}
    for f in range(5):
        n = 25
        centre = np.column_stack([rng.integers(10, 30, n) * 0.5, rng.integers(-8, 8, n) * 0.5, np.zeros(n)])
        label = rng.integers(0, 2, n)
        gt[f"f{f}"] = Boxes(centre, np.tile([1.0, 1.0, 1.0], (n, 1)), np.zeros(n), label)
        m = 30
        p_centre = np.column_stack([rng.integers(10, 30, m) * 0.5, rng.integers(-8, 8, m) * 0.5, np.zeros(m)])
        pred[f"f{f}"] = Boxes(p_centre, np.tile([1.2, 0.9, 1.0], (m, 1)), rng.integers(-4, 4, m) * 0.5,
                              rng.integers(0, 2, m), score=rng.integers(1, 5, m) * 0.25)
    assert_matches_devkit(evaluate(gt, pred), to_eval_boxes(gt, False), to_eval_boxes(pred, True))


def test_missing_class_and_no_predictions_match_devkit() -> None:
    gt, pred = random_case(11)
    for b in gt.values():  # drop every pedestrian from the ground truth
        keep = b.label != 2
        b.__init__(b.center[keep], b.size[keep], b.yaw[keep], b.label[keep])
    vehicles_only = {f: b.select(b.label == 0) for f, b in pred.items()}  # nothing for cyclists
    result = evaluate(gt, vehicles_only)
    assert result.classes["Pedestrian"] is None
    assert result.classes["VulnerableVehicle"].ap == 0.0 and result.classes["VulnerableVehicle"].ate == 1.0
    assert_matches_devkit(result, to_eval_boxes(gt, False), to_eval_boxes(vehicles_only, True))


def test_ignore_boxes_equal_devkit_without_them() -> None:
    """Ignore boxes (and large ignore regions) at x >= 150 m, far from every other object."""
    rng = np.random.default_rng(21)
    gt, pred = {}, {}
    on_ignore: dict[str, set[int]] = {}
    for f in range(6):
        n = 12
        centre = np.column_stack([rng.uniform(5, 100, n), rng.uniform(-30, 30, n), np.zeros(n)])
        size, yaw, label = rng.uniform(0.5, 5, (n, 3)), rng.uniform(-3, 3, n), rng.integers(0, 3, n)
        # 3 ignore boxes of ordinary size and one 30 m x 30 m ignore region per frame.
        ig_c = np.array([[160.0, -20.0, 0.0], [175.0, 0.0, 0.0], [160.0, 20.0, 0.0], [215.0, 0.0, 0.0]])
        ig_s = np.array([[4.0, 2.0, 1.5], [2.0, 1.0, 1.7], [1.0, 1.0, 1.8], [30.0, 30.0, 3.0]])
        ig_l = rng.integers(0, 3, 4)
        gt[f"f{f}"] = Boxes(np.vstack([centre, ig_c]), np.vstack([size, ig_s]), np.concatenate([yaw, np.zeros(4)]),
                            np.concatenate([label, ig_l]), ignore=np.r_[np.zeros(n, bool), np.ones(4, bool)])
        seen = rng.random(n) < 0.8
        pc = [centre[seen] + rng.normal(0, 0.7, (seen.sum(), 3))]
        ps, py, pl = [size[seen] * 1.1], [yaw[seen] + 0.2], [label[seen]]
        # Predictions on the ignore boxes (within 0.3 m) and inside the region (up to 12 m off centre),
        # with the ignore box's class; plus one of another class, which must stay a false positive.
        near = ig_c[:3] + np.column_stack([rng.uniform(-0.3, 0.3, (3, 2)), np.zeros(3)])
        inside = ig_c[3] + np.column_stack([rng.uniform(-12, 12, (3, 2)), np.zeros(3)])
        other = ig_c[1:2] + np.array([[0.1, 0.1, 0.0]])
        pc += [near, inside, other]
        ps += [np.tile([3.0, 1.5, 1.5], (7, 1))]
        py += [np.zeros(7)]
        pl += [ig_l[:3], np.full(3, ig_l[3]), np.array([(ig_l[1] + 1) % 3])]
        centre_p = np.vstack(pc)
        pred[f"f{f}"] = Boxes(centre_p, np.vstack(ps), np.concatenate(py), np.concatenate(pl),
                              score=rng.uniform(0.3, 1.0, len(centre_p)))
        on_ignore[f"f{f}"] = set(range(len(centre_p) - 7, len(centre_p) - 1))
    result = evaluate(gt, pred)
    gt_eb = to_eval_boxes(gt, False, keep=lambda f, k: not gt[f].ignore[k])
    pred_eb = to_eval_boxes(pred, True, keep=lambda f, k: k not in on_ignore[f])
    assert_matches_devkit(result, gt_eb, pred_eb)
    counted = evaluate({f: b.select(~b.ignore) for f, b in gt.items()}, pred)  # ignore boxes removed instead
    assert all(counted.classes[n].ap < result.classes[n].ap for n in CLASS_NAMES)


def test_custom_range_matches_devkit_on_prefiltered_boxes() -> None:
    gt, pred = random_case(5)
    result = evaluate(gt, pred, EvalSettings(max_range=80.0, bins=((0.0, 30.0), (30.0, math.inf))))
    near = {f: b.select(np.hypot(b.center[:, 0], b.center[:, 1]) <= 80) for f, b in gt.items()}
    near_pred = {f: b.select(np.hypot(b.center[:, 0], b.center[:, 1]) <= 80) for f, b in pred.items()}
    ref = detection.evaluate_nuscenes_style(to_eval_boxes(near, False), to_eval_boxes(near_pred, True),
                                            verify_coordinate_system=False)
    for name in result.evaluated_classes:
        assert result.classes[name].ap == pytest.approx(ref[f"{name}/mAP"], abs=TOL)
        assert result.classes[name].ate == pytest.approx(ref[f"{name}/mATE"], abs=TOL)
    assert list(result.bins) == ["0-30", "30-inf"]
