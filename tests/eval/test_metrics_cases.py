"""Metric values worked out by hand on tiny cases (independent of the devkit), and input errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tp_plugin.data.types import Boxes
from tp_plugin.eval.metrics import EvalSettings, evaluate, nd_score
from tp_plugin.eval.report import format_report, result_to_json

SIZE = (4.0, 2.0, 1.5)


def boxes(xy: list[tuple[float, float]], label: int = 0, score: list[float] | None = None,
          size: tuple[float, float, float] = SIZE, yaw: float = 0.0, ignore: list[bool] | None = None) -> Boxes:
    n = len(xy)
    centre = np.column_stack([np.array(xy, dtype=float).reshape(n, 2), np.zeros(n)])
    return Boxes(centre, np.tile(size, (n, 1)), np.full(n, yaw), np.full(n, label),
                 ignore=None if ignore is None else np.array(ignore),
                 score=None if score is None else np.array(score, dtype=float))


def test_perfect_predictions() -> None:
    gt = {"a": boxes([(10, 0), (20, 5)]), "b": boxes([(30, -5)])}
    pred = {k: Boxes(b.center, b.size, b.yaw, b.label, score=np.full(len(b), 0.9)) for k, b in gt.items()}
    r = evaluate(gt, pred)
    assert r.evaluated_classes == ["Vehicle"]
    m = r.classes["Vehicle"]
    assert (m.ap, m.ate, m.ase, m.aoe) == pytest.approx((1.0, 0.0, 0.0, 0.0), abs=1e-12)
    assert r.nds == pytest.approx(1.0) and r.map == pytest.approx(1.0)
    assert r.classes["Pedestrian"] is None and r.bins["0-50"]["Pedestrian"] is None
    # The devkit would divide the (zero) errors by 27 as well; with no errors both summaries agree.
    assert r.devkit_summary["NDS"] == pytest.approx(1.0)


def test_offset_match_counts_only_at_larger_thresholds() -> None:
    gt = {"a": boxes([(10, 0)])}
    pred = {"a": boxes([(10.7, 0)], score=[0.8])}
    m = evaluate(gt, pred).classes["Vehicle"]
    assert m.ap_per_threshold == pytest.approx({0.5: 0.0, 1.0: 1.0, 2.0: 1.0, 4.0: 1.0})
    assert m.ap == pytest.approx(0.75)
    assert m.ate == pytest.approx(0.7)


def test_half_recall_ap() -> None:
    # Precision 1 up to recall 0.5, then 0: (40 points of 0.9) / 90 / 0.9 = 4 / 9.
    gt = {"a": boxes([(10, 0), (40, 10)])}
    pred = {"a": boxes([(10, 0)], score=[0.6])}
    assert evaluate(gt, pred).classes["Vehicle"].ap == pytest.approx(4 / 9)


def test_false_positive_ranked_first_lowers_precision() -> None:
    gt = {"a": boxes([(10, 0)])}
    pred = {"a": boxes([(60, 0), (10, 0)], score=[0.9, 0.5])}
    # The only TP comes second: (recall, precision) goes (0, 0) -> (1, 0.5), linearly interpolated:
    # precision 0.005 i at recall point i; sum over i = 21..100 of (0.005 i - 0.1) = 16.2; / 90 / 0.9.
    assert evaluate(gt, pred).classes["Vehicle"].ap == pytest.approx(0.2)


def test_orientation_and_scale_errors() -> None:
    gt = {"a": boxes([(10, 0)], yaw=0.5)}
    flipped = {"a": boxes([(10, 0)], score=[0.9], yaw=0.5 + math.pi)}
    wrapped = {"a": boxes([(10, 0)], score=[0.9], yaw=0.5 - 2 * math.pi + 0.25)}
    doubled = {"a": boxes([(10, 0)], score=[0.9], yaw=0.5, size=tuple(2 * s for s in SIZE))}
    assert evaluate(gt, flipped).classes["Vehicle"].aoe == pytest.approx(math.pi)
    assert evaluate(gt, wrapped).classes["Vehicle"].aoe == pytest.approx(0.25)
    assert evaluate(gt, doubled).classes["Vehicle"].ase == pytest.approx(1 - 1 / 8)


def test_greedy_matching_by_score_takes_the_closest_unmatched_gt() -> None:
    gt = {"a": boxes([(10, 0), (11.5, 0)])}
    pred = {"a": boxes([(10.8, 0), (11.3, 0)], score=[0.9, 0.8])}
    # 0.9 goes first and takes the GT at 11.5 (0.7 m); 0.8 is left with the one at 10 (1.3 m).
    # The error curve is 0.7 up to recall 0.5, then rises linearly to the cumulative mean 1.0:
    # (40 * 0.7 + sum over i = 51..100 of (0.4 + 0.006 i)) / 90 = 70.65 / 90.
    m = evaluate(gt, pred).classes["Vehicle"]
    assert m.ate == pytest.approx(70.65 / 90)
    assert m.ap_per_threshold[2.0] == pytest.approx(1.0)


def test_classes_only_match_their_own_class() -> None:
    gt = {"a": boxes([(10, 0)], label=2)}
    pred = {"a": boxes([(10, 0)], label=0, score=[0.9])}
    r = evaluate(gt, pred)
    assert r.evaluated_classes == ["Pedestrian"]
    assert r.classes["Pedestrian"].ap == 0.0 and r.classes["Pedestrian"].ate == 1.0
    assert r.nds == 0.0


def test_ignore_boxes_and_regions() -> None:
    gt = {"a": Boxes(np.array([[10.0, 0, 0], [30.0, 0, 0], [60.0, 0, 0]]),
                     np.array([SIZE, SIZE, (20.0, 20.0, 3.0)]), np.zeros(3), np.zeros(3, np.int64),
                     ignore=np.array([False, True, True]))}
    # One TP, one prediction on the ignore box, one 7 m off centre inside the 20 m ignore region.
    pred = {"a": boxes([(10, 0), (30.2, 0), (66, 3)], score=[0.5, 0.9, 0.8])}
    m = evaluate(gt, pred).classes["Vehicle"]
    assert m.num_gt == 1 and m.num_ignore == 2
    assert m.ap == pytest.approx(1.0)  # neither higher-scored prediction is a false positive
    no_region = {"a": gt["a"].select(np.array([0, 1]))}
    assert evaluate(no_region, pred).classes["Vehicle"].ap == pytest.approx(0.2)  # 7 m off: a ranked-first FP
    # A false positive after the last TP still costs the final recall point: (89 * 0.9 + 0.4) / 81.
    late_fp = {"a": boxes([(10, 0), (90, 0)], score=[0.5, 0.1])}
    assert evaluate(gt, late_fp).classes["Vehicle"].ap == pytest.approx(80.5 / 81)
    only_ignore = {"a": gt["a"].select(np.array([1, 2]))}
    with pytest.raises(ValueError, match="nothing to evaluate"):
        evaluate(only_ignore, pred)


def test_range_filter_and_bins() -> None:
    gt = {"a": boxes([(0, 0), (30, 0), (70, 0), (250, 0), (250.5, 0)])}
    pred = {"a": boxes([(30, 0), (250, 0), (250.5, 0)], score=[0.9, 0.8, 0.7])}
    r = evaluate(gt, pred)
    m = r.classes["Vehicle"]
    assert m.num_gt == 3 and m.num_pred == 2  # range 0 and > 250 m are out, as in the devkit
    assert r.bins["0-50"]["Vehicle"] == pytest.approx(1.0)
    assert r.bins["50-100"]["Vehicle"] == 0.0
    assert r.bins["100-inf"]["Vehicle"] == pytest.approx(1.0)
    short = evaluate(gt, pred, EvalSettings(max_range=100.0))
    assert short.bins["100-inf"]["Vehicle"] is None


def test_frames_without_ground_truth_count_as_false_positives() -> None:
    gt = {"a": boxes([(10, 0)])}
    pred = {"a": boxes([(10, 0)], score=[0.5]), "b": boxes([(10, 0)], score=[0.9])}
    r = evaluate(gt, pred)
    assert r.num_frames == 2 and r.classes["Vehicle"].ap == pytest.approx(0.2)  # as a ranked-first FP


def test_nds_formula_clips_errors_at_one() -> None:
    assert nd_score(0.5, {"ATE": 2.0, "ASE": 0.2, "AOE": 0.4}) == pytest.approx((2.5 + 0 + 0.8 + 0.6) / 8)


def test_bad_inputs() -> None:
    gt = {"a": boxes([(10, 0)])}
    with pytest.raises(ValueError, match="no scores"):
        evaluate(gt, {"a": boxes([(10, 0)])})
    with pytest.raises(ValueError, match="sizes must be > 0"):
        evaluate(gt, {"a": boxes([(10, 0)], score=[0.5], size=(0.0, 1.0, 1.0))})
    with pytest.raises(ValueError, match="NaN"):
        evaluate({"a": boxes([(math.nan, 0)])}, {})
    with pytest.raises(ValueError, match="scores must be in"):
        evaluate(gt, {"a": boxes([(10, 0)], score=[1.5])})
    with pytest.raises(ValueError, match="nothing to evaluate"):
        evaluate({"a": boxes([(300, 0)])}, {})
    with pytest.raises(ValueError, match="dist_th_tp"):
        EvalSettings(dist_th_tp=3.0)
    with pytest.raises(ValueError, match="lo < hi"):
        EvalSettings(bins=((50.0, 10.0),))


def test_json_contract_and_table() -> None:
    gt = {"a": boxes([(10, 0), (70, 0)]), "b": boxes([(20, 3)], label=1)}
    pred = {"a": boxes([(10.3, 0), (71, 0)], score=[0.9, 0.4]), "b": boxes([(20, 3.4)], label=1, score=[0.7])}
    r = evaluate(gt, pred)
    js = result_to_json(r)
    assert list(js) == ["NDS", "mAP", "mATE", "mASE", "mAOE", "classes", "bins", "zod_devkit_summary"]
    assert list(js["classes"]) == ["Vehicle", "VulnerableVehicle", "Pedestrian"]
    assert js["classes"]["Pedestrian"] is None
    assert set(js["classes"]["Vehicle"]) == {"AP", "ATE", "ASE", "AOE"}
    assert list(js["bins"]) == ["0-50", "50-100", "100-inf"]
    assert js["bins"]["50-100"] == {"Vehicle": r.bins["50-100"]["Vehicle"], "VulnerableVehicle": None,
                                    "Pedestrian": None}
    assert js["mATE"] == pytest.approx((r.classes["Vehicle"].ate + r.classes["VulnerableVehicle"].ate) / 2)
    text = format_report(r)
    for needle in ("NDS", "mATE", "AP VulnerableVehicle", "[0, 50)", "[100, inf)", f"{r.nds:.3f}", "27 class names"):
        assert needle in text
