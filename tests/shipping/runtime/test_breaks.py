"""Sequence breaks: the thresholds that decide whether the streaming state is carried or reset."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from tp_plugin.data.transforms import pose_from_xy_yaw
from tp_plugin.data.types import Scan
from tp_plugin.runtime import BreakPolicy, sequence_break


def scan(t: float, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> Scan:
    return Scan(np.zeros((1, 4), np.float32), t, pose_from_xy_yaw(x, y, yaw))


POLICY = BreakPolicy(max_time_gap_s=0.3, max_translation_m=5.0, max_rotation_rad=0.2)


def test_consecutive_scans_carry_the_state():
    prev = scan(0.0, 10.0, 5.0, 1.0)
    assert sequence_break(prev, scan(0.1, 12.9, 5.4, 1.15), POLICY) is None


@pytest.mark.parametrize(
    ("current", "phrase"),
    [
        (scan(0.31), "time gap 0.310 s > 0.3 s"),
        (scan(0.0), "time does not advance"),
        (scan(-0.1), "time does not advance"),
        (scan(0.1, 5.01), "pose jump 5.01 m > 5 m"),
        (scan(0.1, 3.0, 4.02), "pose jump 5.02 m > 5 m"),
        (scan(0.1, 0.0, 0.0, 0.21), "pose jump 0.210 rad > 0.2 rad"),
    ],
)
def test_breaks_are_detected_with_a_reason(current, phrase):
    reason = sequence_break(scan(0.0), current, POLICY)
    assert reason is not None and reason.startswith(phrase)


def test_rotation_jump_is_measured_in_the_ego_frame_not_the_world():
    # a jump of 6 m seen from a rotated ego is still 6 m; a 0.1 rad turn at any heading is 0.1 rad
    prev = scan(0.0, 100.0, -50.0, 2.5)
    assert sequence_break(prev, scan(0.1, 100.0 + 6 * np.cos(2.5), -50.0 + 6 * np.sin(2.5), 2.5), POLICY)
    assert sequence_break(prev, scan(0.1, 100.0, -50.0, 2.6), POLICY) is None


def test_start_of_stream_and_bad_poses():
    assert sequence_break(None, scan(0.0), POLICY) == "start of stream"
    bad = scan(0.1)
    bad.pose[0, 0] = np.nan
    assert sequence_break(scan(0.0), bad, POLICY) == "pose is not a rigid transform"
    sheared = scan(0.1)
    sheared.pose[0, 1] = 0.5
    assert sequence_break(scan(0.0), sheared, POLICY) == "pose is not a rigid transform"


def test_policy_is_validated():
    with pytest.raises(ValidationError):
        BreakPolicy(max_time_gap_s=0.0)
    with pytest.raises(ValidationError):
        BreakPolicy(max_gap=1.0)
    assert BreakPolicy().max_time_gap_s == 0.5
