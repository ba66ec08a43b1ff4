"""Issue 4: the mocha_core building blocks against slow, obviously-correct references."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from mocha_core.backbones import SmallBackbone, build_backbone
from mocha_core.backbones.efficientnetv2 import Conv2dSame, select_timm_state
from mocha_core.hourglass import Hourglass3D
from mocha_core.lookup import CombinedGeoEncodingVolume, linear_sample_1d
from mocha_core.motif import MotifChannelAttention, high_pass
from mocha_core.remp import REMP
from mocha_core.update import ConvGRU, ConvLSTMCell, MultiLevelGRUUpdate, MultiLevelLSTMUpdate
from mocha_core.upsample import context_upsample
from mocha_core.volumes import GroupCorrelation, build_gwc_volume


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def test_high_pass_equals_dense_all_ones_conv():
    x = torch.randn(2, 6, 7, 9, dtype=torch.float64)
    dense = x - F.conv2d(x, torch.ones(6, 6, 3, 3, dtype=x.dtype) / 9, padding=1)  # upstream's formula
    torch.testing.assert_close(high_pass(x), dense)
    a, b = x[:, :4], x[:, 4:]
    ha, hb = high_pass(a, b)
    torch.testing.assert_close(torch.cat((ha, hb), 1), dense)


def test_gwc_volume_equals_loops():
    left, right = torch.randn(1, 8, 3, 10, dtype=torch.float64), torch.randn(1, 8, 3, 10, dtype=torch.float64)
    vol = build_gwc_volume(left, right, 5, 2)
    ref = torch.zeros(1, 2, 5, 3, 10, dtype=torch.float64)
    for g in range(2):
        for d in range(5):
            for x in range(d, 10):
                ref[0, g, d, :, x] = (left[0, 4 * g:4 * g + 4, :, x] * right[0, 4 * g:4 * g + 4, :, x - d]).mean(0)
    torch.testing.assert_close(vol, ref)


def test_gwc_from_warped_joins_the_same_interface():
    left, right = torch.randn(2, 8, 4, 12), torch.randn(2, 8, 4, 12)
    shifted = torch.zeros(2, 8, 6, 4, 12)
    for d in range(6):
        shifted[:, :, d, :, d:] = right[..., :12 - d]
    gc = GroupCorrelation(4)
    torch.testing.assert_close(gc.from_warped(left, shifted), gc.stereo(left, right, 6))


def test_linear_sample_equals_grid_sample_align_corners():
    vol = torch.randn(5, 3, 11, dtype=torch.float64)
    pos = torch.rand(5, 9, dtype=torch.float64) * 16 - 3  # includes out-of-range taps
    grid = torch.stack((2 * pos / 10 - 1, torch.zeros_like(pos)), -1)[:, None]  # N x 1 x K x 2
    ref = F.grid_sample(vol[:, :, None], grid, align_corners=True, padding_mode="zeros")[:, :, 0]
    torch.testing.assert_close(linear_sample_1d(vol, pos), ref)


def test_combined_lookup_equals_grid_sample_reference():
    b, c, d, h, w, r = 1, 4, 16, 3, 10, 2
    ml, mr = torch.randn(b, 6, h, w, dtype=torch.float64), torch.randn(b, 6, h, w, dtype=torch.float64)
    geo = torch.randn(b, c, d, h, w, dtype=torch.float64)
    disp = torch.rand(b, 1, h, w, dtype=torch.float64) * 8
    out = CombinedGeoEncodingVolume(ml, mr, geo, levels=2, radius=r)  # computes in float32, as upstream
    # Reference: IGEV's formulation with grid_sample on B*H*W x C x 1 x L rows.
    gv = geo.permute(0, 3, 4, 1, 2).reshape(b * h * w, c, 1, d)
    corr = torch.einsum("bcyx,bcyz->byxz", ml, mr).reshape(b * h * w, 1, 1, w)
    dx = torch.linspace(-r, r, 2 * r + 1, dtype=torch.float64).view(1, 1, -1, 1)
    xs = torch.arange(w, dtype=torch.float64).view(1, 1, w).expand(b, h, w).reshape(-1, 1, 1, 1)
    parts = []
    for i in range(2):
        def samp(v, x):
            g = torch.cat([2 * x / (v.shape[-1] - 1) - 1, torch.zeros_like(x)], -1)
            return F.grid_sample(v, g, align_corners=True).view(b, h, w, -1)
        x0 = dx + disp.reshape(-1, 1, 1, 1) / 2 ** i
        parts += [samp(gv, x0), samp(corr, xs / 2 ** i - disp.reshape(-1, 1, 1, 1) / 2 ** i + dx)]
        gv = F.avg_pool2d(gv, [1, 2], stride=[1, 2])
        corr = F.avg_pool2d(corr, [1, 2], stride=[1, 2])
    ref = torch.cat(parts, -1).permute(0, 3, 1, 2)
    got = out(disp)
    assert got.shape == (b, 2 * (c + 1) * (2 * r + 1), h, w) and out.channels == got.shape[1]
    torch.testing.assert_close(got.double(), ref, atol=1e-5, rtol=1e-5)


def test_context_upsample_of_constant_is_constant_inside():
    low = torch.full((1, 1, 4, 5), 3.0)
    w = torch.softmax(torch.randn(1, 9, 16, 20), 1)
    up = context_upsample(low, w)
    assert up.shape == (1, 16, 20)
    torch.testing.assert_close(up[:, 4:-4, 4:-4], torch.full((1, 8, 12), 3.0))


def test_remp_output_is_min_of_d_and_minus_r():
    remp = REMP().eval()
    d = torch.rand(1, 1, 32, 48) * 10 - 2
    with torch.no_grad():
        corr, r = remp(d, torch.randn(1, 3, 32, 48), torch.randn(1, 3, 32, 48), return_residual=True)
    torch.testing.assert_close(d + corr, torch.minimum(d, -r))


def test_lstm_cell_aliasing_versus_textbook():
    torch.manual_seed(1)
    upd = MultiLevelLSTMUpdate(hidden_dims=(8, 8, 8), corr_channels=5).eval()
    torch.manual_seed(1)
    txt = MultiLevelLSTMUpdate(hidden_dims=(8, 8, 8), corr_channels=5, cell_aliasing=False).eval()
    txt.load_state_dict(upd.state_dict())
    hidden = [torch.tanh(torch.randn(1, 8, 16 // 2 ** i, 24 // 2 ** i)) for i in range(3)]
    gates = [list(torch.randn(4, 1, 8, 16 // 2 ** i, 24 // 2 ** i)) for i in range(3)]
    corr, disp = torch.randn(1, 5, 16, 24), torch.rand(1, 1, 16, 24)
    with torch.no_grad():
        s_a, m_a, d_a = upd(upd.init_state(hidden), gates, corr, disp)
        s_t, m_t, d_t = txt(txt.init_state(hidden), gates, corr, disp)
        # Step 1: c0 = h0 in both, so identical; the aliased state then carries c = h.
        torch.testing.assert_close(d_a, d_t)
        assert all(torch.equal(c, h) for c, h in zip(s_a["c"], s_a["h"]))
        assert not torch.equal(s_t["c"][0], s_t["h"][0])
        _, _, d_a2 = upd(s_a, gates, corr, disp)
        _, _, d_t2 = txt(s_t, gates, corr, disp)
    assert (d_a2 - d_t2).abs().max() > 1e-4
    assert m_a.shape == (1, 32, 16, 24) and upd.lstm16.m is not None and upd.lstm04.m is None


def test_lstm_cell_uses_unmogrified_cell_state():
    cell = ConvLSTMCell(hidden_dim=4, input_dim=4, mogrifier=True)
    h, x = torch.randn(1, 4, 5, 5), torch.randn(1, 4, 5, 5)
    b = [torch.zeros(1, 4, 5, 5)] * 4
    c_new, _ = cell(h, h, *b, x)
    xm, hm = cell.m(x, h)
    hx = torch.cat([hm, xm], 1)
    expect = h * torch.sigmoid(cell.conv_ft(hx)) + torch.sigmoid(cell.conv_it(hx)) * torch.tanh(cell.conv_c_t(hx))
    torch.testing.assert_close(c_new, expect)


@pytest.mark.parametrize("kind", ["gru", "lstm"])
def test_stacked_gate_convs_equal_one_conv_per_gate(kind):
    """The fused gate path (one conv over stacked weights) against the plain conv-per-gate reference,
    forward and backward, with odd sizes; parameters keep their per-gate names (checkpoints unchanged)."""
    torch.manual_seed(0)
    if kind == "gru":
        cell = ConvGRU(hidden_dim=6, input_dim=10)
    else:
        cell = ConvLSTMCell(hidden_dim=6, input_dim=6, mogrifier=True)
    n_bias = 3 if kind == "gru" else 4
    h = torch.randn(2, 6, 7, 9, requires_grad=True)
    xs = [torch.randn(2, 5, 7, 9), torch.randn(2, 5 if kind == "gru" else 1, 7, 9)]
    biases = [torch.randn(2, 6, 7, 9) for _ in range(n_bias)]
    args = (h, *biases, *xs) if kind == "gru" else (h, h, *biases, *xs)
    outs, grads = {}, {}
    for fused in (False, True):
        cell.fuse_gates = fused
        out = cell(*args)
        out = torch.cat(out) if isinstance(out, tuple) else out
        grads[fused] = torch.autograd.grad(out.square().sum(), [h, *cell.parameters()])
        outs[fused] = out.detach()
    torch.testing.assert_close(outs[True], outs[False], rtol=1e-6, atol=1e-6)
    for a, b in zip(grads[True], grads[False]):
        # Weight gradients are sums over B x H x W whose order differs between the two GEMM shapes:
        # float32 rounding relative to the gradient's scale, not to each (possibly cancelling) element.
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6 * float(b.abs().max()))
    names = {n.split(".")[0] for n, _ in cell.named_parameters()}
    assert names >= ({"convz", "convr", "convq"} if kind == "gru" else {"conv_ft", "conv_it", "conv_c_t", "conv_ot"})


def test_gru_update_shapes():
    upd = MultiLevelGRUUpdate(hidden_dims=(8, 8, 8), corr_channels=36)
    hidden = [torch.zeros(2, 8, 16 // 2 ** i, 20 // 2 ** i) for i in range(3)]
    gates = [list(torch.zeros(3, 2, 8, 16 // 2 ** i, 20 // 2 ** i)) for i in range(3)]
    state, mask, delta = upd(upd.init_state(hidden), gates, torch.zeros(2, 36, 16, 20), torch.zeros(2, 1, 16, 20))
    assert delta.shape == (2, 1, 16, 20) and mask.shape == (2, 32, 16, 20) and len(state["h"]) == 3


def test_hourglass_generic_guides_and_outputs():
    hg = Hourglass3D(in_channels=8, guide_channels=(64, 192, 160), out_channels=1).eval()
    x = torch.randn(1, 8, 16, 8, 16)
    guides = [torch.randn(1, 64, 4, 8), torch.randn(1, 192, 2, 4), torch.randn(1, 160, 1, 2)]
    assert hg(x, guides).shape == (1, 1, 16, 8, 16)


@pytest.mark.parametrize("variant", ["v1.0", "v1.1"])
def test_mca_shapes_and_input_width(variant):
    mca = MotifChannelAttention({"8x": 6, "16x": 10}, variant=variant)
    left = {"8x": torch.randn(1, 6, 8, 8), "16x": torch.randn(1, 10, 4, 4)}
    right = {k: torch.randn_like(v) for k, v in left.items()}
    out = mca(left, right if variant == "v1.1" else None)
    assert {k: v.shape for k, v in out.items()} == {k: v.shape for k, v in left.items()}
    assert mca.sw["8x"].in_channels == (12 if variant == "v1.1" else 6)


def test_conv2d_same_pads_right_and_bottom():
    conv = Conv2dSame(1, 1, 3, stride=2, bias=False)
    conv.weight.data.zero_()
    conv.weight.data[0, 0, 2, 2] = 1.0  # picks the bottom-right tap
    x = torch.arange(16.0).view(1, 1, 4, 4)
    # TF SAME for 4 -> 2 with k3 s2 pads 0 before and 1 after, so tap (2, 2) of output (1, 1) is padding.
    assert conv(x)[0, 0].tolist() == [[10.0, 0.0], [0.0, 0.0]]


def test_backbones_shapes():
    outs = SmallBackbone()(torch.zeros(1, 3, 64, 96))
    assert [tuple(o.shape[2:]) for o in outs] == [(32, 48), (16, 24), (8, 12), (4, 6), (2, 3)]
    with pytest.raises(ValueError, match="unknown backbone"):
        build_backbone("resnet")
    effnet = build_backbone("tf_efficientnetv2_l")
    assert effnet.channels == [32, 64, 96, 224, 384]
    keys = effnet.state_dict()
    assert "blocks.5.24.conv_pwl.weight" in keys and "blocks.6.0.conv_pw.weight" not in keys


def test_timm_state_selection_drops_head_and_unbuilt_stages():
    net = build_backbone("tf_efficientnetv2_l")
    timm_like = {k: v.clone() for k, v in net.state_dict().items()}
    timm_like.update({"blocks.6.0.conv_pw.weight": torch.zeros(1), "conv_head.weight": torch.zeros(1),
                      "bn2.weight": torch.zeros(1), "classifier.weight": torch.zeros(1)})
    picked = select_timm_state(net, timm_like)
    net.load_state_dict(picked, strict=False)
    assert "conv_head.weight" not in picked and "blocks.6.0.conv_pw.weight" not in picked
    assert len(picked) == len(net.state_dict())
    del timm_like["blocks.3.0.se.conv_reduce.bias"]
    with pytest.raises(KeyError, match="se.conv_reduce.bias"):
        select_timm_state(net, timm_like)
