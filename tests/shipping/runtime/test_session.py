"""The runtime's onnxruntime sessions: worker threads that do not spin, with the same numbers as spinning ones."""

from __future__ import annotations

import functools

import numpy as np

import tp_plugin.runtime.session as session_module
from tp_plugin.postprocess import PostprocessConfig
from tp_plugin.runtime import StreamingDetector
from tp_plugin.runtime.sources import synthetic_sequence

LOW = PostprocessConfig(score_threshold=0.01)
SPIN_KEYS = ("session.intra_op.allow_spinning", "session.inter_op.allow_spinning")


def spin_entry(options: object, key: str) -> str | None:
    """The session config entry, or None where it is not set (onnxruntime's default: spinning)."""
    try:
        return options.get_session_config_entry(key)  # type: ignore[attr-defined]
    except RuntimeError:  # "SessionOptions does not have configuration with key: ..."
        return None


def test_session_options_turn_spinning_off_unless_asked():
    off = session_module.session_options(2)
    on = session_module.session_options(2, spinning=True)
    assert [spin_entry(off, k) for k in SPIN_KEYS] == ["0", "0"]
    assert [spin_entry(on, k) for k in SPIN_KEYS] == [None, None]
    assert (off.intra_op_num_threads, off.inter_op_num_threads) == (2, 1)


def test_the_detector_sessions_do_not_spin_and_match_spinning_sessions(exported, monkeypatch):
    _, folder = exported("timepillars")
    det = StreamingDetector(folder, postprocess=LOW, threads=2)
    for session in (det.encoder.session, det.dense.session):
        options = session.get_session_options()
        assert [spin_entry(options, k) for k in SPIN_KEYS] == ["0", "0"]
    monkeypatch.setattr(session_module, "session_options",
                        functools.partial(session_module.session_options, spinning=True))
    spinning = StreamingDetector(folder, postprocess=LOW, threads=2)
    assert spin_entry(spinning.dense.session.get_session_options(), SPIN_KEYS[0]) is None
    scans = synthetic_sequence(3, seed=4, grid=det.grid, preset="paper").scans
    boxes = 0
    for scan in scans:  # three frames with state carried: outputs and hidden states agree bit for bit
        a, b = det.step(scan), spinning.step(scan)
        np.testing.assert_array_equal(a.center, b.center)
        np.testing.assert_array_equal(a.score, b.score)
        boxes += len(a.center)
    assert boxes > 0 and det.state is not None and spinning.state is not None
    np.testing.assert_array_equal(det.state, spinning.state)
