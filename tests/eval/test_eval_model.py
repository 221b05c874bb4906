"""`tp eval --model ... --checkpoint ... --data synthetic`: inference, then the same metrics as the files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tp_plugin import registries
from tp_plugin.cli.main import main
from tp_plugin.eval.inference import CheckpointError, load_checkpoint, predict_frames
from tp_plugin.eval.jsonl import read_boxes_jsonl
from tp_plugin.models.weights import save_weights
from tp_plugin.postprocess.pipeline import PostprocessConfig, postprocess


def tiny_model() -> torch.nn.Module:
    registries.load_builtins()
    return registries.MODELS.build(registries.MODELS.preset_config("pointpillars", "tiny"))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    return save_weights(tiny_model(), tmp_path_factory.mktemp("ckpt") / "pp_tiny.safetensors")


def test_model_mode_equals_file_mode_on_saved_boxes(checkpoint: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    common = ["--model", "pointpillars", "--preset", "tiny", "--checkpoint", str(checkpoint), "--data", "synthetic",
              "--data-preset", "fast", "--frames", "2", "--score-threshold", "0.0", "--max-candidates", "300",
              "--top-k", "40"]
    argv = ["eval", *common, "--save-gt", str(tmp_path / "gt.jsonl"), "--save-pred", str(tmp_path / "pred.jsonl"),
            "--json", str(tmp_path / "model.json")]
    assert main(argv) == 0
    table = capsys.readouterr().out
    assert "AP per BEV range bin" in table
    gt = read_boxes_jsonl(tmp_path / "gt.jsonl", "gt")
    pred = read_boxes_jsonl(tmp_path / "pred.jsonl", "pred")
    assert len(gt) == 2 and set(pred) == set(gt)
    # Threshold 0 keeps every cell of the 64 x 64 head grid; the best 300 go to NMS, 40 come out.
    assert all(len(b) == 40 for b in pred.values())
    assert main(["eval", "--gt", str(tmp_path / "gt.jsonl"), "--pred", str(tmp_path / "pred.jsonl"),
                 "--json", str(tmp_path / "files.json")]) == 0
    from_model = json.loads((tmp_path / "model.json").read_text())
    from_files = json.loads((tmp_path / "files.json").read_text())
    assert from_model == from_files


def test_predict_frames_equals_direct_postprocess() -> None:
    import tp_plugin.data.synthetic  # noqa: F401

    model = tiny_model().eval()
    cfg = registries.DATASETS.preset_config("synthetic", "fast")
    cfg.update(split="val", num_frames=2, x_range=list(model.grid.x_range), y_range=list(model.grid.y_range))
    dataset = registries.DATASETS.build(cfg)
    frames = [dataset[0], dataset[1]]
    post = PostprocessConfig(score_threshold=0.0, max_candidates=300, top_k=50)
    gt, pred = predict_frames(model, frames, post, batch_size=2)
    with torch.no_grad():
        out = model(*model.prepare(frames))
    direct = postprocess(out.cls_logits, out.box, model.head_grid, post)
    assert list(gt) == [f.frame_id for f in frames]
    for frame, boxes in zip(frames, direct, strict=True):
        np.testing.assert_array_equal(gt[frame.frame_id].center, frame.boxes.center)
        np.testing.assert_allclose(pred[frame.frame_id].center, boxes.center, atol=1e-5)
        np.testing.assert_allclose(pred[frame.frame_id].score, boxes.score, atol=1e-6)
        assert len(boxes) == 50


def test_checkpoint_errors(tmp_path: Path) -> None:
    """The old import path keeps working; it is tp_plugin.models.weights.load_weights underneath."""
    from safetensors.torch import save_file

    from tp_plugin.models import weights

    assert CheckpointError is weights.CheckpointError
    model = tiny_model()
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(model, tmp_path / "nope.safetensors")
    (tmp_path / "junk.bin").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(model, tmp_path / "junk.bin")
    torch.save({"model": model.state_dict(), "epoch": 3}, tmp_path / "old.pt")  # pickle files are no longer read
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        load_checkpoint(model, tmp_path / "old.pt")
    state = model.state_dict()
    state.pop(next(iter(state)))
    state["extra.weight"] = torch.zeros(1)
    save_file(state, str(tmp_path / "partial.safetensors"))
    with pytest.raises(CheckpointError, match=r"1 missing .*; 1 unexpected \(extra\.weight\)"):
        load_checkpoint(model, tmp_path / "partial.safetensors")
    load_checkpoint(model, save_weights(tiny_model(), tmp_path / "plain.safetensors"))


def test_model_mode_input_errors(checkpoint: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["--model", "pointpillars", "--preset", "tiny", "--checkpoint", str(checkpoint), "--data", "synthetic"]
    cases = [
        (["--model", "pointpillars"], "needs --model, --checkpoint and --data (missing --checkpoint, --data)"),
        ([*base, "--gt", str(tmp_path / "g.jsonl")], "--gt cannot be combined"),
        (["--model", "nopillars", "--checkpoint", str(checkpoint), "--data", "synthetic"], "unknown model type"),
        ([*base[:4], "--checkpoint", str(tmp_path / "x.safetensors"), "--data", "synthetic"], "does not exist"),
        ([*base[:6], "--data", "zodd"], "unknown dataset type 'zodd'"),
        ([*base[:6], "--data", "zod", "--root", str(tmp_path / "nozod")], f"ZOD root {tmp_path / 'nozod'}: no such"),
        ([*base, "--root", str(tmp_path)], "--root: dataset 'synthetic' is not read from a folder"),
        ([*base, "--score-threshold", "0.1", "0.2"], "1 or 3 score thresholds"),
        ([*base, "--frames", "0"], "--frames and --batch-size must be >= 1"),
        ([*base, "--top-k", "0"], "post-processing options: top_k"),
        ([*base, "--device", "toaster"], "unknown torch device"),
        (["--pred", str(tmp_path / "p.jsonl")], "give --gt and --pred (missing --gt)"),
    ]
    for argv, message in cases:
        assert main(["eval", *argv]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert err and err[-1].startswith("tp eval: error: ") and message in err[-1], (argv, err)
    registries.load_builtins()  # weights of another architecture
    mf = save_weights(registries.MODELS.build(registries.MODELS.preset_config("mf_pointpillars", "tiny")),
                      tmp_path / "mf.safetensors")
    assert main(["eval", *base[:4], "--checkpoint", str(mf), "--data", "synthetic"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tp eval: error: ") and len(err.splitlines()) == 1
    assert "model config differs from the checkpoint's (model vs file): " in err and "type \"pointpillars\" vs" in err


def test_recurrent_timepillars_is_evaluated_on_its_keyframe() -> None:
    """predict_frames streams TimePillars warm: each frame's past scans (up to past_scans, 10 by default)
    and keyframe from a reset, keeping the keyframe's maps; the oracle streams the same scans one by one
    through TimePillars.step, carrying the state."""
    import tp_plugin.data.synthetic  # noqa: F401

    registries.load_builtins()
    torch.manual_seed(1)
    model = registries.MODELS.build(registries.MODELS.preset_config("timepillars", "tiny")).eval()
    assert model.state_kind == "hidden" and model.num_scans > 1
    cfg = registries.DATASETS.preset_config("synthetic", "fast")
    cfg.update(split="val", num_frames=2, x_range=list(model.grid.x_range), y_range=list(model.grid.y_range))
    frames = [registries.DATASETS.build(cfg)[i] for i in range(2)]
    post = PostprocessConfig(score_threshold=0.0, max_candidates=200, top_k=30)
    gt, pred = predict_frames(model, frames, post, batch_size=2)
    seq = model.prepare(frames, num_scans=11)
    assert len(seq.points) == 11  # keyframe + all 10 past scans the fast world gives
    state = None
    with torch.no_grad():
        for t, (points, mask) in enumerate(zip(seq.points, seq.masks, strict=True)):
            out, state = model.step(points, mask, seq.transforms[:, t] if t else None, state)
    streamed = postprocess(out.cls_logits, out.box, model.head_grid, post)
    for frame, boxes in zip(frames, streamed, strict=True):
        np.testing.assert_array_equal(gt[frame.frame_id].center, frame.boxes.center)
        np.testing.assert_allclose(pred[frame.frame_id].center, boxes.center, atol=1e-4)
        np.testing.assert_allclose(pred[frame.frame_id].score, boxes.score, atol=1e-5)
        assert len(boxes) == 30
    _, short = predict_frames(model, frames, post, batch_size=2, past_scans=2)  # fewer past scans: other maps
    assert any(not np.allclose(short[f.frame_id].score, pred[f.frame_id].score) for f in frames)
