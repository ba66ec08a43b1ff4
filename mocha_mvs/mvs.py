"""The MoCha-MVS multi-view head, composed from the ``mocha_core`` blocks and built from an
:class:`MVSConfig` that fully determines the architecture. With every motif switch off it is
IGEV-MVS (gangweiX/IGEV, ``IGEV-MVS/core/igev_mvs.py``), checked stage by stage against
``../shared/reference/igev_mvs`` (``tests/test_mvs_igev_fixture.py``).

Forward (test mode), for a reference view and V-1 sources (images in [0, 1] -> ``2 I - 1``):

1. per view: backbone + U-decoder (:class:`mocha_core.extractor.Feature`), the IN stems at 1/2 and
   1/4; the 1/4 decoder output concatenated with the 1/4 stem is the "cat4" map; matching descriptors
   ``desc(conv(cat4))``, L2-normalised over channels;
2. plane sweep at 1/4 over ``num_depths`` planes uniform in inverse depth (index 0 = depth_max):
   correlation with each source, per-pixel view weights, view-weighted mean
   (:mod:`mocha_core.plane_sweep`);
3. ``corr_stem`` (3-D conv 1 -> 8) and a FeatureAtt gate from the reference cat4 map, the hourglass
   with gates from the reference 1/8, 1/16, 1/32 features -> geometry volume ``G`` (1 channel);
4. initial estimate = soft-argmin of ``G`` in hypothesis-index space; GRU states from ``G`` itself
   (its D bins as channels; IGEV-MVS has no context network, so the gates get no context biases);
5. ``iters`` updates with the lookup ``[G_0, C_0, G_1, C_1]`` (radius 4, 2 levels) around the current
   index; convex upsampling x4 of the last index; output = index / (D - 1), the normalised inverse
   depth (0 = depth_max), and the depth ``1 / (1/d_max + n (1/d_min - 1/d_max))`` computed in float64
   as IGEV-MVS's evaluation script does.

MoCha switches (one per component, ``configs/mvs/*.yaml``):

* ``mca`` (the paper's "MCA for feature maps"): the hourglass gates at 1/8 and 1/16 read the
  reference features projected onto their motif channels (MCA's motif channels and their CAMP
  projection, the stereo head's :class:`~mocha_core.motif.MotifChannelAttention`, V1.0 form: the
  motif windows see only the reference view, since there is no single "right" image in MVS);
* ``camp_volume`` (the paper's "correlation volume guided by CAMP"; with ``mca`` on, the whole MCCV):
  the gate applied to the plane-sweep correlation volume (``corr_feature_att``, at the volume's own
  1/4 resolution) reads the motif-projected reference cat4 map instead of the raw map (the 1/4 branch
  that the stereo head never reads); config files may still call it ``camp``;
* ``remp``: REMP (the stereo head's :class:`~mocha_core.remp.REMP`) on the full-resolution index
  estimate, with the reconstruction error ``E = sum_v w_v m_v (I_v->ref - I_ref) / (sum_v w_v m_v + 1e-5)``:
  each source image warped into the reference by the current depth (the paper's E with each source's
  K, R, T; :func:`mocha_core.geometry.warp_by_depth`), ``m_v`` its in-image mask and ``w_v`` its pixel-view
  weight (nearest-upsampled from 1/4);
* ``update``: ``"gru"`` (IGEV-MVS) or ``"lstm"`` (MoCha's ConvLSTM with the 1/16 Mogrifier).

Confidence (for fusion): the probability mass of ``softmax(G)`` within +-2 bins of the final index
estimate at 1/4 (an IterMVS/MVSNet-style confidence), bilinearly upsampled to full resolution. 1 when
the geometry volume is sure of the final estimate, about 5/D when it is flat.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import ClassVar, Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from mocha_core.extractor import in_stem
from mocha_core.geometry import (
    inverse_depth_hypotheses,
    projection_matrix,
    relative_pose,
    relative_projection,
    scale_intrinsics,
    warp_by_depth,
)
from mocha_core.hourglass import Hourglass3D
from mocha_core.layers import ConvNormAct, FeatureAtt
from mocha_core.lookup import GeometryEncodingVolume, InterleavedLookup
from mocha_core.motif import MotifChannelAttention
from mocha_core.plane_sweep import PixelViewWeight, ViewWeightedAggregation, plane_sweep_correlation
from mocha_core.precision import float32_math, promote_half
from mocha_core.remp import REMP
from mocha_core.update import build_update
from mocha_core.upsample import ContextUpsampler
from mocha_mvs.errors import MochaInputError
from mocha_mvs.heads import DIVISOR, NO_RECORDER, HeadConfig, HeadOutput, Recorder, add_feature_stems, require_multiple

__all__ = ["MVSConfig", "MochaMVS", "build_mvs", "index_to_depth", "confidence_from_volume"]


@dataclass(frozen=True, kw_only=True)
class MVSConfig(HeadConfig):
    """Architecture and inference settings of the MVS head (see ``configs/mvs/*.yaml``); the fields both
    heads have are described in :class:`~mocha_mvs.heads.HeadConfig`.

    ``backbone``: ``"mobilenetv2_100"`` (IGEV-MVS) or ``"small"``. ``timm_stem_act``: IGEV-MVS's
    network as built with timm >= 0.6 (ReLU6 after the stem BN, true) or with timm 0.5.4 (false);
    only meaningful for the MobileNetV2 backbone. ``num_depths``: the inverse-depth planes of the sweep
    (the hypothesis bins). ``corr_groups``: groups of the plane-sweep correlation; ``cost_channels``:
    the cost volume's width after ``corr_stem``; ``spx_channels``: the initial estimate's upsampler
    input. ``mca``: MCA of the reference 1/8 and 1/16 features guides the hourglass; ``camp_volume``:
    the correlation volume guided by CAMP (the paper's second MCCV component; together with ``mca``
    the MCCV); ``remp``: see the module docstring. ``k_scaling``: how K is brought to 1/4 resolution
    for the sweep: ``"plain"`` (``K[:2] / 4``, IGEV-MVS, what its weights were trained with) or
    ``"pixel_center"`` (the project's convention, for new training). ``sweep_matrices``: the warp's
    float32 arithmetic, ``"projection"`` (``P_src @ inv(P_ref)`` on 4 x 4 projection matrices, as
    IGEV-MVS; needed to match its fixture to float noise) or ``"pose"`` (``K_src R K_ref^-1``).
    ``depth_chunk``: planes warped at a time (memory only). ``cell_aliasing``: the stereo LSTM's
    upstream state aliasing (false: a real cell state; no MVS weights were ever trained with it).
    """

    # Keys of earlier configs (and of the bundled weights' embedded configs) -> today's fields.
    RENAMED: ClassVar[dict[str, str]] = {"camp": "camp_volume"}

    head: Literal["mocha_mvs"] = "mocha_mvs"
    backbone: Literal["mobilenetv2_100", "small"] = "mobilenetv2_100"
    freeze_backbone: bool = False
    match_channels: int = 48
    stem4_channels: int = 48
    update: Literal["gru", "lstm"] = "gru"
    cell_aliasing: bool = False
    remp: bool = False
    iters: int = 32
    timm_stem_act: bool = True
    num_depths: int = 64
    corr_groups: int = 1
    cost_channels: int = 8
    spx_channels: int = 32
    mca: bool = False
    camp_volume: bool = False
    k_scaling: Literal["plain", "pixel_center"] = "plain"
    sweep_matrices: Literal["projection", "pose"] = "projection"
    depth_chunk: int = 8

    @property
    def corr_channels(self) -> int:
        return self.corr_levels * 2 * (2 * self.corr_radius + 1) * self.corr_groups

    @property
    def backbone_name(self) -> str:
        if self.backbone == "mobilenetv2_100" and not self.timm_stem_act:
            return "mobilenetv2_100_timm054"
        return self.backbone


def index_to_depth(index_norm: torch.Tensor, depth_min: torch.Tensor, depth_max: torch.Tensor) -> torch.Tensor:
    """Normalised inverse-depth index (0 = depth_max, 1 = depth_min) -> depth, in float64, cast to float32.

    IGEV-MVS's evaluation converts with the float64 depth range; doing the same keeps the last ulps.
    An index so far below 0 that the inverse depth is not positive gives depth 0 (invalid) instead of
    a negative or infinite depth (IGEV-MVS never clamps; inside the range nothing changes).

    Args:
        index_norm: ``B x 1 x H x W``; depth_min, depth_max: ``B``.

    Returns:
        ``B x 1 x H x W`` float32 depth.

    Example:
        >>> index_to_depth(torch.tensor([[[[0.0, 1.0]]]]), torch.tensor([2.0]), torch.tensor([4.0])).tolist()
        [[[[4.0, 2.0]]]]
    """
    inv_near = (1.0 / depth_min.double()).view(-1, 1, 1, 1)
    inv_far = (1.0 / depth_max.double()).view(-1, 1, 1, 1)
    inv = inv_far + index_norm * (inv_near - inv_far)
    valid = inv > 0
    return torch.where(valid, 1.0 / torch.where(valid, inv, torch.ones_like(inv)), torch.zeros_like(inv)).float()


def confidence_from_volume(prob: torch.Tensor, index: torch.Tensor, radius: int = 2) -> torch.Tensor:
    """Probability mass within ``radius`` bins of the rounded estimate.

    Args:
        prob: ``B x D x H x W`` (sums to 1 over D).
        index: ``B x 1 x H x W`` fractional bin index.

    Returns:
        ``B x 1 x H x W`` in [0, 1].

    Example:
        >>> p = torch.zeros(1, 8, 1, 1); p[0, 3] = 0.5; p[0, 7] = 0.5
        >>> confidence_from_volume(p, torch.full((1, 1, 1, 1), 2.6)).item()
        0.5
    """
    d = prob.shape[1]
    centre = index.round().long()
    total = torch.zeros_like(index)
    for off in range(-radius, radius + 1):
        k = centre + off
        inside = (k >= 0) & (k < d)
        total = total + torch.gather(prob, 1, k.clamp(0, d - 1)) * inside
    return total.clamp(0.0, 1.0)


class MochaMVS(nn.Module):
    """MoCha-MVS / IGEV-MVS. ``forward(images, intrinsics, cam_T_world, depth_min, depth_max, ...)``.

    Args:
        images: ``B x V x 3 x H x W`` in [0, 1], view 0 the reference (H, W multiples of 32).
        intrinsics: ``B x V x 3 x 3`` at H x W; cam_T_world: ``B x V x 4 x 4`` (world -> camera).
        depth_min, depth_max: ``B`` (the reference's range; float64 keeps the final conversion exact).
        iters: update iterations (default ``config.iters``).
        test_mode: True upsamples only the final estimate; False also the initial and every
            iteration's estimate (training).
        recorder: receives the intermediate stages (names as in the IGEV-MVS fixture).

    Returns:
        :class:`~mocha_mvs.heads.HeadOutput`: ``estimate`` the normalised inverse-depth index, ``depth``
        and ``confidence`` (each ``B x 1 x H x W``) and, with ``test_mode=False``, ``initial`` and
        ``iterations`` (normalised indices) for the loss.
    """

    def __init__(self, config: MVSConfig):
        super().__init__()
        self.config = cfg = config
        require_multiple("num_depths", cfg.num_depths, 8, "the hourglass halves D three times")
        require_multiple("match_channels", cfg.match_channels, cfg.corr_groups, "its groups are corr_groups")
        (c4, c8, c16, c32), cat4 = add_feature_stems(self, cfg)
        self.pixel_view_weight = PixelViewWeight(num_groups=cfg.corr_groups, hidden=16, depth_chunk=cfg.depth_chunk)
        cc = cfg.cost_channels
        self.corr_stem = ConvNormAct(cfg.corr_groups, cc, 3, stride=1, padding=1, dim=3, norm="batch")
        self.corr_feature_att = FeatureAtt(cv_channels=cc, feat_channels=cat4)
        motif_channels = {}
        if cfg.mca:
            motif_channels.update({"8x": c8, "16x": c16})
        if cfg.camp_volume:
            motif_channels["4x"] = cat4
        # MCA's motif channels and their CAMP projection, per scale that reads them; "mccv" (upstream's
        # name for the same module in the stereo head) is the state-dict prefix of the bundled weights.
        self.mccv = (MotifChannelAttention(motif_channels, variant="v1.0", windows=cfg.mca_windows)
                     if motif_channels else None)
        self.cost_agg = Hourglass3D(in_channels=cc, guide_channels=(c8, c16, c32), out_channels=1)
        # Training-only upsampler of the initial estimate (upstream spx_4 -> spx_2 -> spx).
        self.spx_4 = in_stem(cat4, cfg.spx_channels, stride=1)
        self.init_upsampler = ContextUpsampler(mask_channels=cfg.spx_channels, stem_channels=cfg.stem2_channels,
                                               norm="instance")
        h4, h8, h16 = cfg.hidden_dims
        self.conv_hidden_1 = nn.Conv2d(cfg.num_depths, h4, 3, padding=1, stride=1)
        self.conv_hidden_2 = nn.Conv2d(h4, h8, 3, padding=1, stride=2)
        self.conv_hidden_4 = nn.Conv2d(h8, h16, 3, padding=1, stride=2)
        self.update_block = build_update(kind=cfg.update, hidden_dims=cfg.hidden_dims, corr_channels=cfg.corr_channels,
                                         cell_aliasing=cfg.cell_aliasing)
        self.upsampler = ContextUpsampler(mask_channels=32, stem_channels=cfg.stem2_channels, norm="batch")
        self.REMP = REMP(error_channels=3, image_channels=3, channels=32) if cfg.remp else None

    # ------------------------------------------------------------------ pieces
    def _view_features(self, img_n: torch.Tensor, stem_2x: torch.Tensor, recorder: Recorder):
        """``B x 3 x H x W`` and its 1/2 stem -> ([x4, x8, x16, x32], cat4, L2-normalised descriptors)."""
        f = self.feature(img_n)
        stem_4x = self.stem_4(stem_2x)
        cat4 = torch.cat((f[0], stem_4x), 1)  # B x (c4 + s4) x H/4 x W/4
        desc = self.match(cat4)
        desc = desc / torch.norm(desc, 2, 1, True)
        for i, x in enumerate(f):
            recorder.append(f"feat/x{4 * 2 ** i}", x, dim=1)
        recorder.append("feat/stem_4x", stem_4x, dim=1)
        recorder.append("match/desc_norm", desc, dim=1)
        return f, cat4, desc

    def _quarter_K(self, K: torch.Tensor) -> torch.Tensor:
        return scale_intrinsics(K, 0.25, 0.25, pixel_center=self.config.k_scaling == "pixel_center")

    @float32_math
    def _reconstruction_error(self, images_n, intrinsics, cam_T_world, depth_up, weights):
        """REMP's E: view-weighted mean of (source warped by depth - reference), ``B x 3 x H x W``.

        In float32 with autocast off: the warp's ``K_src @ t`` at full resolution is ~6e5 mm px on DTU
        (float16 overflows), and E is a small difference of two images.
        """
        ref_n = images_n[:, 0]
        num = torch.zeros_like(ref_n)
        den = torch.full_like(depth_up, 1e-5)
        for v in range(1, images_n.shape[1]):
            src_T_ref = relative_pose(cam_T_world[:, v], cam_T_world[:, 0])
            warped, valid = warp_by_depth(images_n[:, v], intrinsics[:, v], intrinsics[:, 0], src_T_ref, depth_up)
            w = F.interpolate(weights[v - 1], size=depth_up.shape[2:], mode="nearest") * valid
            num = num + w * (warped - ref_n)
            den = den + w
        return num / den

    @staticmethod
    def _check_inputs(images: torch.Tensor, intrinsics: torch.Tensor, cam_T_world: torch.Tensor) -> None:
        if images.dim() != 5 or images.shape[2] != 3 or images.shape[1] < 2:
            raise MochaInputError(f"mvs input: expected B x V x 3 x H x W images with V >= 2, got "
                                  f"{tuple(images.shape)}")
        b, nv, _, h, w = images.shape
        if h % DIVISOR or w % DIVISOR:
            raise MochaInputError(f"mvs input: image size {w}x{h} is not a multiple of {DIVISOR} (the features "
                                  f"go down to 1/32 and back); resize, e.g. DTU 1600x1200 -> 1600x1152")
        if tuple(intrinsics.shape) != (b, nv, 3, 3) or tuple(cam_T_world.shape) != (b, nv, 4, 4):
            raise MochaInputError(f"mvs input: intrinsics {tuple(intrinsics.shape)} / cam_T_world "
                                  f"{tuple(cam_T_world.shape)} do not match {b} x {nv} views")

    # ------------------------------------------------------------------ forward
    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_T_world: torch.Tensor,
                depth_min: torch.Tensor, depth_max: torch.Tensor, iters: int | None = None, test_mode: bool = True,
                recorder: Recorder = NO_RECORDER) -> HeadOutput:
        cfg = self.config
        self._check_inputs(images, intrinsics, cam_T_world)
        iters = cfg.iters if iters is None else iters
        if iters < 1:
            raise MochaInputError(f"iters must be >= 1, got {iters}")
        nv, (h, w) = images.shape[1], images.shape[-2:]
        d_num = cfg.num_depths
        images_n = 2 * images - 1.0
        intrinsics = intrinsics.float()
        cam_T_world = cam_T_world.float()

        # Features of every view, plane sweep of each source against the reference.
        stem_2x = self.stem_2(images_n[:, 0])
        recorder.record("feat/stem_2x_ref", stem_2x)
        ref_f, ref_cat4, ref_desc = self._view_features(images_n[:, 0], stem_2x, recorder)
        K4 = self._quarter_K(intrinsics)
        P4 = None
        if cfg.sweep_matrices == "projection":
            P4 = torch.stack([projection_matrix(K4[:, v], cam_T_world[:, v]) for v in range(nv)], 1)  # B x V x 4 x 4
        depths = inverse_depth_hypotheses(depth_min.float(), depth_max.float(), d_num)  # B x D
        recorder.record("input/depth_samples", depths[0])
        agg = ViewWeightedAggregation()
        weights = []
        for v in range(1, nv):
            desc = self._view_features(images_n[:, v], self.stem_2(images_n[:, v]), recorder)[2]
            src_T_ref = relative_pose(cam_T_world[:, v], cam_T_world[:, 0])
            src_P_ref = None if P4 is None else relative_projection(P4[:, v], P4[:, 0])
            corr = plane_sweep_correlation(ref_desc, desc, K4[:, 0], K4[:, v], src_T_ref, depths, cfg.corr_groups,
                                           cfg.depth_chunk, src_P_ref)  # B x G x D x H/4 x W/4
            weight = self.pixel_view_weight(corr)  # B x 1 x H/4 x W/4
            agg.add(corr, weight)
            weights.append(weight)
            recorder.append("corr/per_view", corr, dim=1)
            del corr, desc  # freed before the next view's volume is built
        cost = agg.result()  # B x G x D x H/4 x W/4
        del agg
        recorder.record("corr/view_weight", functools.partial(torch.stack, weights, 1))
        recorder.record("corr/cost_volume", cost)

        # Aggregation into the geometry volume G, guided by the reference features (or their MCA).
        guide4 = ref_cat4
        guides = [ref_f[1], ref_f[2], ref_f[3]]
        if self.mccv is not None:
            maps = {"4x": ref_cat4, "8x": ref_f[1], "16x": ref_f[2]}
            motif = self.mccv({k: maps[k] for k in self.mccv.sw})
            if cfg.mca:
                guides = [motif["8x"], motif["16x"], ref_f[3]]
            if cfg.camp_volume:
                guide4 = motif["4x"]
        volume = self.corr_feature_att(self.corr_stem(cost), guide4)  # B x 8 x D x H/4 x W/4
        recorder.record("gev/corr_feature_att", volume)
        geo = self.cost_agg(volume, guides)  # B x 1 x D x H/4 x W/4
        recorder.record("gev/geo_volume", geo)
        del volume

        # Initial estimate: soft-argmin over the hypothesis bins; recurrent states from G itself.
        hidden = self.conv_hidden_1(geo.squeeze(1))
        hidden_2 = self.conv_hidden_2(hidden)
        hidden_4 = self.conv_hidden_4(hidden_2)
        state = self.update_block.init_state([torch.tanh(x) for x in (hidden, hidden_2, hidden_4)])
        # No context network in IGEV-MVS: the gate biases are zero (adding 0.0 leaves every value as is).
        gates = [(0.0,) * self.update_block.n_gates] * 3
        # The soft-argmin in float32 (CUDA autocast's softmax does so, CPU's does not): it starts the
        # estimate that positions every lookup, and bfloat16 probabilities (each rounded by up to 2^-9 of
        # itself) move it by up to index / 512, ~0.1 bin at the near end.
        prob = F.softmax(promote_half(geo.squeeze(1)), dim=1)  # B x D x H/4 x W/4
        bins = torch.arange(0, d_num, 1, device=prob.device).view(1, d_num, 1, 1).float()
        index = torch.sum(bins * prob, dim=1, keepdim=True)  # B x 1 x H/4 x W/4, fractional hypothesis index
        recorder.record_many("init/", disp=index, net04=state["h"][0], net08=state["h"][1], net16=state["h"][2])

        init_up = None
        if recorder.enabled or not test_mode:
            init_up, logits = self.init_upsampler(index, self.spx_4(ref_cat4), stem_2x, scale=1.0, return_logits=True)
            init_up = init_up / (d_num - 1)
            recorder.record_many("init/", spx_logits=logits, disp_up=init_up)

        # Updates of the index with the lookup [G_0, C_0, G_1, C_1] around it.
        lookup = InterleavedLookup(GeometryEncodingVolume(geo.float(), levels=cfg.corr_levels, radius=cfg.corr_radius),
                                   GeometryEncodingVolume(cost.float(), levels=cfg.corr_levels, radius=cfg.corr_radius))
        iterations = []
        index_up = None
        for t in range(iters):
            index = index.detach()
            corr = lookup(index)  # B x corr_channels x H/4 x W/4
            last = t == iters - 1
            upsample = last or not test_mode or recorder.enabled
            state, mask_feat, delta = self.update_block(state, gates, corr, index, need_mask=upsample)
            index = index + delta
            if not upsample:
                continue
            index_up, logits = self.upsampler(index, mask_feat, stem_2x, scale=1.0, return_logits=True)
            index_norm_up = index_up / (d_num - 1)
            recorder.record_many(f"iter{t + 1}/", corr=corr, delta=delta, disp=index, mask_feat_4=mask_feat,
                                 spx_logits=logits, disp_up=index_norm_up, net04=state["h"][0], net08=state["h"][1],
                                 net16=state["h"][2],
                                 depth=functools.partial(index_to_depth, index_norm_up, depth_min, depth_max))
            if last and self.REMP is not None:
                depth_up = index_to_depth(index_norm_up, depth_min, depth_max)
                error = self._reconstruction_error(images_n, intrinsics, cam_T_world, depth_up, weights)
                recorder.record("remp/error", error)
                index_up = index_up + self.REMP(index_up, error, images_n[:, 0])
            if not test_mode:
                iterations.append(index_up / (d_num - 1))

        index_norm = index_up / (d_num - 1)
        confidence = F.interpolate(confidence_from_volume(prob, index), size=(h, w), mode="bilinear",
                                   align_corners=False)
        return HeadOutput(estimate=index_norm, initial=init_up, iterations=iterations,
                          depth=index_to_depth(index_norm, depth_min, depth_max), confidence=confidence)


def build_mvs(config: MVSConfig) -> MochaMVS:
    """Build the head from its config (the only way the architecture is chosen)."""
    return MochaMVS(config)

