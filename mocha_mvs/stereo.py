"""The MoCha-Stereo two-view head, composed from the ``mocha_core`` blocks and built from a
:class:`StereoConfig` that fully determines the architecture.

Forward (test mode, upstream ``Mocha.forward``): images in [0, 255] -> ``2 I / 255 - 1``; shared
feature net + stems on both views; matching descriptors; group-wise correlation (8 groups, D =
max_disp / 4) -> corr_stem -> FeatureAtt; MCA/CAMP guidance -> hourglass -> G; soft-argmin initial
disparity; context net -> hidden states and gate biases; ``iters`` updates with the combined
geometry/correlation lookup; convex upsampling of the last estimate; REMP on it.

Inputs of any size are padded to a multiple of 32 (replicate, split as evenly as possible with the
extra pixel at the bottom/right, as upstream's ``InputPadder``) and the output is cropped back exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from mocha_core.batchnorm import freeze_batchnorm
from mocha_core.extractor import ContextNetwork, in_stem
from mocha_core.hourglass import Hourglass3D
from mocha_core.layers import Conv3d, ConvNormAct, FeatureAtt
from mocha_core.lookup import CombinedGeoEncodingVolume
from mocha_core.motif import MotifChannelAttention
from mocha_core.precision import float32_math, promote_half
from mocha_core.remp import REMP
from mocha_core.update import build_update, update_gates
from mocha_core.upsample import ContextUpsampler
from mocha_core.volumes import build_gwc_volume
from mocha_mvs.errors import MochaInputError
from mocha_mvs.heads import DIVISOR, NO_RECORDER, HeadConfig, HeadOutput, Recorder, add_feature_stems, require_multiple

__all__ = ["StereoConfig", "MochaStereo", "build_stereo", "pad_to_multiple", "unpad", "official_disp_warp"]


@dataclass(frozen=True, kw_only=True)
class StereoConfig(HeadConfig):
    """Architecture and inference settings of the stereo head (see ``configs/stereo/*.yaml``); the fields
    both heads have are described in :class:`~mocha_mvs.heads.HeadConfig`.

    ``mca_variant``: ``"v1.1"`` (repository code) or ``"v1.0"`` (released checkpoint layout).
    ``max_disp``: the disparity range of the correlation volume (pixels at full resolution);
    ``gwc_groups``: its correlation groups. ``context_widths``: the context network's widths.
    ``update``: ``"lstm"`` (MoCha) or ``"gru"`` (IGEV). ``cell_aliasing``: upstream's LSTM state bug
    (keep true for official weights). ``remp_negate_input``: the 2024-07-04 REMP that negated the
    disparity at its input (false = current code, the fixtures' form).
    """

    head: Literal["mocha_stereo"] = "mocha_stereo"
    backbone: Literal["tf_efficientnetv2_l", "small"] = "tf_efficientnetv2_l"
    freeze_backbone: bool = True
    match_channels: int = 96
    stem4_channels: int = 128
    update: Literal["lstm", "gru"] = "lstm"
    cell_aliasing: bool = True
    remp: bool = True
    iters: int = 16
    mca_variant: Literal["v1.0", "v1.1"] = "v1.1"
    max_disp: int = 192
    gwc_groups: int = 8
    context_widths: tuple[int, int, int] = (64, 96, 128)
    remp_negate_input: bool = False

    @property
    def corr_channels(self) -> int:
        return self.corr_levels * (2 * self.corr_radius + 1) * (self.gwc_groups + 1)


def pad_to_multiple(x: torch.Tensor, divisor: int = DIVISOR) -> tuple[torch.Tensor, tuple[int, int, int, int]]:
    """Replicate-pad ``B x C x H x W`` to multiples of ``divisor``; returns the tensor and
    ``(left, right, top, bottom)``. The smaller half goes left/top (upstream 'sintel' mode)."""
    h, w = x.shape[-2:]
    ph = (-h) % divisor
    pw = (-w) % divisor
    pads = (pw // 2, pw - pw // 2, ph // 2, ph - ph // 2)
    if ph == 0 and pw == 0:
        return x, pads
    return F.pad(x, pads, mode="replicate"), pads


def unpad(x: torch.Tensor, pads: tuple[int, int, int, int]) -> torch.Tensor:
    """Inverse of :func:`pad_to_multiple` on ``... x H' x W'``."""
    left, right, top, bottom = pads
    h, w = x.shape[-2:]
    return x[..., top:h - bottom, left:w - right]


@float32_math
def official_disp_warp(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Upstream REMP warp (AANet ``disp_warp``): sample ``img`` at ``(x - d, y)``, bilinear, border padding.

    It differs from :func:`mocha_core.geometry.stereo_warp` on purpose: coordinates are normalised by
    ``W - 1``/``H - 1`` (align_corners=True style) but ``grid_sample`` runs with align_corners=False,
    so the sample really lands at ``(x - d) W/(W-1) - 0.5`` and ``y H/(H-1) - 0.5``; and the padding
    is 'border', not zeros. The released weights were trained with this, so it is reproduced here
    and the shared geometry function is left alone.

    Args:
        img: ``B x C x H x W``; disp: ``B x 1 x H x W``.

    Returns:
        ``B x C x H x W``, float32 for float16/bfloat16 inputs: it runs with autocast off, since a
        half-precision column index near 1248 is only known to 1 px (float16) or 8 px (bfloat16).
    """
    b, _, h, w = img.shape
    xs = torch.arange(w, device=img.device, dtype=img.dtype).view(1, 1, w) - disp[:, 0]  # B x H x W
    ys = torch.arange(h, device=img.device, dtype=img.dtype).view(1, h, 1).expand_as(xs)
    grid = torch.stack((2 * xs / (w - 1) - 1, 2 * ys / (h - 1) - 1), dim=-1)  # B x H x W x 2, (x, y)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=False)


class MochaStereo(nn.Module):
    """MoCha-Stereo. ``forward(left, right, iters=None, test_mode=True, recorder=NO_RECORDER)``.

    Args:
        left, right: ``B x 3 x H x W`` in [0, 255] (any H, W; padded internally to /32).
        iters: update iterations (default ``config.iters``).
        test_mode: True upsamples only the final disparity; False also the initial one and every
            iteration's (training; REMP on the last).
        recorder: receives the intermediate stages (names as in the reference fixtures).

    Returns:
        :class:`~mocha_mvs.heads.HeadOutput`: ``estimate`` the disparity ``B x 1 x H x W`` (pixels) and,
        with ``test_mode=False``, ``initial`` and ``iterations`` for the loss.
    """

    def __init__(self, config: StereoConfig):
        super().__init__()
        self.config = config
        cfg = config
        require_multiple("max_disp", cfg.max_disp, 32, "the hourglass halves D/4 three times")
        require_multiple("match_channels", cfg.match_channels, cfg.gwc_groups, "its groups are gwc_groups")
        (c4, c8, c16, c32), cat4 = add_feature_stems(self, cfg)
        self.corr_stem = ConvNormAct(cfg.gwc_groups, cfg.gwc_groups, 3, stride=1, padding=1, dim=3, norm="batch")
        self.corr_feature_att = FeatureAtt(cv_channels=cfg.gwc_groups, feat_channels=cat4)
        # MCA's motif channels and their CAMP projection at 1/8 and 1/16, which guide the hourglass
        # (upstream's module "mccv", the state-dict prefix). The 1/4 output is never read by the
        # hourglass upstream, so that branch is not built.
        self.mccv = MotifChannelAttention({"8x": c8, "16x": c16}, variant=cfg.mca_variant, windows=cfg.mca_windows)
        self.cost_agg = Hourglass3D(in_channels=cfg.gwc_groups, guide_channels=(c8, c16, c32),
                                    out_channels=cfg.gwc_groups)
        self.classifier = Conv3d(cfg.gwc_groups, 1, 3, 1, 1, bias=False)
        # Training-only upsampler of the initial disparity (spx_4 -> spx_2 -> spx upstream).
        self.spx_4 = in_stem(cat4, 24, stride=1)
        self.init_upsampler = ContextUpsampler(mask_channels=24, stem_channels=cfg.stem2_channels, norm="instance")
        h4, h8, h16 = cfg.hidden_dims
        # Upstream orders the context heads (1/16, 1/8, 1/4).
        self.cnet = ContextNetwork(out_dims=((h16, h8, h4), (h16, h8, h4)), norm="batch", downsample=2, num_levels=3,
                                   widths=cfg.context_widths)
        n_gates = update_gates(cfg.update)
        self.context_zqr_convs = nn.ModuleList(nn.Conv2d(d, d * n_gates, 3, padding=1) for d in cfg.hidden_dims)
        self.update_block = build_update(kind=cfg.update, hidden_dims=cfg.hidden_dims, corr_channels=cfg.corr_channels,
                                         cell_aliasing=cfg.cell_aliasing)
        self.upsampler = ContextUpsampler(mask_channels=32, stem_channels=cfg.stem2_channels, norm="batch")
        self.REMP = REMP(error_channels=3, image_channels=3, channels=32) if cfg.remp else None

    def freeze_bn(self) -> None:
        """Put every 2-D BatchNorm in eval mode, also after a SyncBatchNorm conversion by
        :func:`mocha_core.batchnorm.convert_sync_batchnorm` (upstream training does this; BN3d keeps training)."""
        freeze_batchnorm(self, "bn2d")

    def _refine(self, disp_up: torch.Tensor, left_n: torch.Tensor, right_n: torch.Tensor, recorder: Recorder):
        d = -disp_up if self.config.remp_negate_input else disp_up
        error = official_disp_warp(right_n, d) - left_n  # B x 3 x H x W
        correction, r = self.REMP(d, error, left_n, return_residual=True)
        recorder.record("remp_r", r)
        return disp_up + correction

    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int | None = None, test_mode: bool = True,
                recorder: Recorder = NO_RECORDER) -> HeadOutput:
        if left.dim() != 4 or left.shape[1] != 3 or left.shape != right.shape:
            raise MochaInputError(f"stereo input: expected two B x 3 x H x W images of one size, got "
                                  f"{tuple(left.shape)} and {tuple(right.shape)}")
        iters = self.config.iters if iters is None else iters
        if iters < 1:
            raise MochaInputError(f"iters must be >= 1, got {iters}")
        left, pads = pad_to_multiple(left)
        right, _ = pad_to_multiple(right)
        left_n = 2 * (left / 255.0) - 1.0
        right_n = 2 * (right / 255.0) - 1.0

        b = left.shape[0]
        # Both views through the shared networks as one batch (per-sample results are the same; one
        # larger batch keeps both threads busy on the small 1/16 and 1/32 layers).
        both = torch.cat((left_n, right_n), 0)  # 2B x 3 x H x W
        feats = self.feature(both)
        stem_2 = self.stem_2(both)
        f0 = torch.cat((feats[0], self.stem_4(stem_2)), 1)  # 2B x (c4 + s4) x H/4 x W/4
        match = self.match(f0)
        fl = [f0[:b]] + [f[:b] for f in feats[1:]]
        fr = [f0[b:]] + [f[b:] for f in feats[1:]]
        fl0, stem_2x = fl[0], stem_2[:b]
        match_left, match_right = match[:b], match[b:]
        d4 = self.config.max_disp // 4
        gwc = build_gwc_volume(match_left, match_right, d4, self.config.gwc_groups)  # B x G x D x H/4 x W/4
        gwc = self.corr_feature_att(self.corr_stem(gwc), fl0)
        motif = self.mccv({"8x": fl[1], "16x": fl[2]}, {"8x": fr[1], "16x": fr[2]})
        geo = self.cost_agg(gwc, [motif["8x"], motif["16x"], fl[3]])  # B x G x D x H/4 x W/4
        # The soft-argmin in float32 (CUDA autocast's softmax does so, CPU's does not): it positions the
        # first lookup, and a bfloat16 disparity of 40 (1/4 resolution) is only known to 1/4 px.
        prob = F.softmax(promote_half(self.classifier(geo).squeeze(1)), dim=1)  # B x D x H/4 x W/4
        disp_values = torch.arange(d4, device=prob.device, dtype=prob.dtype).view(1, d4, 1, 1)
        disp = (prob * disp_values).sum(1, keepdim=True)  # B x 1 x H/4 x W/4
        recorder.record_many("", feat_left_cat0=fl0, feat_left_1=fl[1], feat_left_2=fl[2], feat_left_3=fl[3],
                             match_left=match_left, match_right=match_right, gwc_att=gwc, mca_1=motif["8x"],
                             mca_2=motif["16x"], geo_G=geo, d0=disp)

        init_up = None
        if not test_mode:
            init_up = unpad(self.init_upsampler(disp, self.spx_4(fl0), stem_2x), pads)

        cnet = self.cnet(left_n)
        hidden = [torch.tanh(x[0]) for x in cnet]
        gates = [list(conv(torch.relu(x[1])).split(conv.out_channels // self.update_block.n_gates, dim=1))
                 for x, conv in zip(cnet, self.context_zqr_convs)]
        state = self.update_block.init_state(hidden)
        lookup = CombinedGeoEncodingVolume(match_left, match_right, geo, levels=self.config.corr_levels,
                                           radius=self.config.corr_radius)

        iterations = []
        disp_up = None
        for t in range(iters):
            disp = disp.detach()
            corr = lookup(disp)  # B x corr_channels x H/4 x W/4
            if t == 0:
                recorder.record("geo_feat_it1", corr)
            last = t == iters - 1
            state, mask_feat, delta = self.update_block(state, gates, corr, disp, need_mask=last or not test_mode)
            disp = disp + delta
            recorder.append("disp_q_iters", disp, dim=0)
            if test_mode and not last:
                continue
            disp_up = self.upsampler(disp, mask_feat, stem_2x)
            if last:
                recorder.record("pre_remp", disp_up)
                if self.REMP is not None:
                    disp_up = self._refine(disp_up, left_n, right_n, recorder)
                recorder.record("final", disp_up)
            if not test_mode:
                iterations.append(unpad(disp_up, pads))
        return HeadOutput(estimate=unpad(disp_up, pads), initial=init_up, iterations=iterations)


def build_stereo(config: StereoConfig) -> MochaStereo:
    """Build the head from its config (the only way the architecture is chosen)."""
    return MochaStereo(config)
