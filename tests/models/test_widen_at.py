"""`transfer.widen` with a column (`PATTERN@N`): new input channels inserted inside a tensor's input width.

The oracle is PointPillars itself: an MF PointPillars whose weights come from a PointPillars, its encoder's
first layer widened with a zero column at the time lag's place (`encoder.linear@4`: x, y, z, intensity,
then the lag), computes exactly the PointPillars maps on the same points, whatever their time lags.
"""

from __future__ import annotations

import pytest
import torch

from tp_plugin.models.weights import parse_widen, transfer_weights
from tp_plugin.registries import MODELS, load_builtins
from tp_plugin.train.config import TransferConfig

load_builtins()


def _points(n: int = 4000, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor([-1.0, -14.0, -2.5, 0.0]), torch.tensor([27.0, 14.0, 3.0, 1.0])
    return lo + (hi - lo) * torch.rand(2, n, 4, generator=gen), torch.rand(2, n, generator=gen) < 0.8


def test_mf_widened_from_pointpillars_at_the_time_lag_computes_pointpillars() -> None:
    torch.manual_seed(0)
    pp = MODELS.build(MODELS.preset_config("pointpillars", "tiny")).eval()
    with torch.no_grad():  # non-trivial norms, so a misplaced column could not hide in them
        for name, buf in pp.named_buffers():
            if name.endswith("running_mean"):
                buf.normal_(0.0, 0.2)
            elif name.endswith("running_var"):
                buf.uniform_(0.5, 1.5)
    mf = MODELS.build(MODELS.preset_config("mf_pointpillars", "tiny")).eval()
    report = transfer_weights(mf, pp.state_dict(), widen=["encoder.linear@4"])
    assert report.widened == ["encoder.linear.weight"]
    assert not report.missing and not report.shape_mismatch and not report.unexpected
    w_pp, w_mf = pp.encoder.linear.weight, mf.encoder.linear.weight
    assert w_mf.shape[1] == w_pp.shape[1] + 1
    torch.testing.assert_close(w_mf[:, :4], w_pp[:, :4], atol=0, rtol=0)
    torch.testing.assert_close(w_mf[:, 5:], w_pp[:, 4:], atol=0, rtol=0)
    assert torch.count_nonzero(w_mf[:, 4]) == 0
    pts, mask = _points()
    lag = torch.randint(0, 3, (2, pts.shape[1], 1)).float() * 0.1
    lagged = torch.cat([pts, lag], dim=2)
    with torch.no_grad():
        bev = pp.encoder(pts, mask)
        torch.testing.assert_close(mf.encoder(lagged, mask), bev, atol=1e-5, rtol=1e-5)
        want, got = pp(pts, mask), mf(lagged, mask)
    torch.testing.assert_close(got.cls_logits, want.cls_logits, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(got.box, want.box, atol=1e-5, rtol=1e-5)
    assert bev.abs().max() > 0.5  # the pillar features are not vanishing, so the comparison can fail:
    appended = MODELS.build(MODELS.preset_config("mf_pointpillars", "tiny")).eval()  # without the column, the
    transfer_weights(appended, pp.state_dict(), widen=["encoder.linear"])  # lag's place holds to_center's weights
    with torch.no_grad():
        assert (appended.encoder(lagged, mask) - bev).abs().max() > 0.1


def test_widen_at_a_column_keeps_both_sides_and_refuses_a_column_past_the_width() -> None:
    src = {"a.weight": torch.randn(4, 3, 1, 1)}
    model = torch.nn.Module()
    model.a = torch.nn.Conv2d(5, 4, 1, bias=False)
    report = transfer_weights(model, src, widen=["a@1"])
    assert report.widened == ["a.weight"]
    torch.testing.assert_close(model.a.weight[:, :1], src["a.weight"][:, :1], atol=0, rtol=0)
    torch.testing.assert_close(model.a.weight[:, 3:], src["a.weight"][:, 1:], atol=0, rtol=0)
    assert torch.count_nonzero(model.a.weight[:, 1:3]) == 0
    x = torch.randn(1, 3, 2, 2)
    wide = torch.cat([x[:, :1], torch.randn(1, 2, 2, 2), x[:, 1:]], dim=1)
    torch.testing.assert_close(model.a(wide), torch.nn.functional.conv2d(x, src["a.weight"]))
    at_end = torch.nn.Conv2d(5, 4, 1, bias=False)
    transfer_weights(at_end, {"weight": src["a.weight"]}, widen=["weight@3"])  # @width: appended, as no column
    torch.testing.assert_close(at_end.weight[:, :3], src["a.weight"], atol=0, rtol=0)
    with pytest.raises(ValueError, match=r"widen a@4: a.weight has 3 input columns in the file.*0\.\.3"):
        transfer_weights(model, src, widen=["a@4"])


@pytest.mark.parametrize("entry", ["a@", "@2", "a@x", "a@-1"])
def test_a_malformed_widen_entry_is_refused_in_the_config(entry: str) -> None:
    with pytest.raises(ValueError, match="expected PATTERN or PATTERN@N"):
        parse_widen(entry)
    with pytest.raises(ValueError, match="expected PATTERN or PATTERN@N"):
        TransferConfig(widen=(entry,))
    assert parse_widen("dense.head") == ("dense.head", None) and parse_widen("encoder.linear@4") == (
        "encoder.linear", 4)
