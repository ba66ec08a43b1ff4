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

* ``mca``: the hourglass gates at 1/8 and 1/16 read the MCA/CAMP outputs of the reference features
  (the stereo head's :class:`~mocha_core.motif.MotifChannelAttention`, V1.0 form: the motif windows
  see only the reference view, since there is no single "right" image in MVS);
* ``camp``: the CAMP-guided correlation volume: the gate applied to the plane-sweep correlation
  volume (``corr_feature_att``, at the volume's own 1/4 resolution) reads the MCA/CAMP output of the
  reference cat4 map instead of the raw map (the MCA branch at 1/4 that the stereo head never reads);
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

import dataclasses
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

from mocha_core.extractor import Feature, MatchingDescriptor, in_stem
from mocha_core.geometry import (
    inverse_depth_hypotheses,
    projection_matrix,
    relative_pose,
    scale_intrinsics,
    warp_by_depth,
)
from mocha_core.hourglass import Hourglass3D
from mocha_core.layers import ConvNormAct, FeatureAtt
from mocha_core.lookup import GeometryEncodingVolume
from mocha_core.motif import MotifChannelAttention
from mocha_core.plane_sweep import PixelViewWeight, ViewWeightedAggregation, plane_sweep_correlation
from mocha_core.remp import REMP
from mocha_core.update import MultiLevelGRUUpdate, MultiLevelLSTMUpdate
from mocha_core.upsample import ContextUpsampler, context_upsample
from mocha_mvs.errors import MochaInputError

__all__ = ["MVSConfig", "MochaMVS", "build_mvs", "DIVISOR", "index_to_depth", "confidence_from_volume"]

DIVISOR = 32


@dataclass(frozen=True)
class MVSConfig:
    """Architecture and inference settings of the MVS head (see ``configs/mvs/*.yaml``).

    ``backbone``: ``"mobilenetv2_100"`` (IGEV-MVS) or ``"small"``. ``timm_stem_act``: IGEV-MVS's
    network as built with timm >= 0.6 (ReLU6 after the stem BN, true) or with timm 0.5.4 (false);
    only meaningful for the MobileNetV2 backbone. ``k_scaling``: how K is brought to 1/4 resolution
    for the sweep: ``"plain"`` (``K[:2] / 4``, IGEV-MVS, what its weights were trained with) or
    ``"pixel_center"`` (the project's convention, for new training). ``sweep_matrices``: the warp's
    float32 arithmetic, ``"projection"`` (``P_src @ inv(P_ref)`` on 4 x 4 projection matrices, as
    IGEV-MVS; needed to match its fixture to float noise) or ``"pose"`` (``K_src R K_ref^-1``).
    ``depth_chunk``: planes warped at a time (memory only). ``cell_aliasing``: the stereo LSTM's
    upstream state aliasing (false: a real cell state; no MVS weights were ever trained with it).
    """

    head: Literal["mocha_mvs"] = "mocha_mvs"
    backbone: Literal["mobilenetv2_100", "small"] = "mobilenetv2_100"
    timm_stem_act: bool = True
    backbone_channels: tuple[int, ...] | None = None
    freeze_backbone: bool = False
    num_depths: int = 64
    corr_groups: int = 1
    match_channels: int = 48
    stem2_channels: int = 32
    stem4_channels: int = 48
    cost_channels: int = 8
    spx_channels: int = 32
    hidden_dims: tuple[int, int, int] = (128, 128, 128)
    corr_levels: int = 2
    corr_radius: int = 4
    update: Literal["gru", "lstm"] = "gru"
    cell_aliasing: bool = False
    mca: bool = False
    camp: bool = False
    mca_windows: int = 4
    remp: bool = False
    k_scaling: Literal["plain", "pixel_center"] = "plain"
    sweep_matrices: Literal["projection", "pose"] = "projection"
    iters: int = 32
    depth_chunk: int = 8
    notes: str = ""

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
    inv_min = (1.0 / depth_min.double()).view(-1, 1, 1, 1)
    inv_max = (1.0 / depth_max.double()).view(-1, 1, 1, 1)
    inv = inv_max + index_norm * (inv_min - inv_max)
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
        test_mode: True returns only the final estimate; False also the initial and per-iteration
            upsampled estimates (training).
        intermediates: a dict to fill with the recorded stages (names as in the IGEV-MVS fixture).

    Returns:
        dict with ``depth``, ``index_norm`` and ``confidence`` (each ``B x 1 x H x W``) and, with
        ``test_mode=False``, ``init_index_norm`` and ``index_norm_iters`` (list) for the loss.
    """

    def __init__(self, config: MVSConfig):
        super().__init__()
        self.config = cfg = config
        if cfg.num_depths % 8:
            raise MochaInputError(f"num_depths must be a multiple of 8 (the hourglass halves D three times), "
                                  f"got {cfg.num_depths}")
        if cfg.match_channels % cfg.corr_groups:
            raise MochaInputError(f"match_channels {cfg.match_channels} is not divisible by corr_groups "
                                  f"{cfg.corr_groups}")
        self.feature = Feature(cfg.backbone_name, cfg.backbone_channels, cfg.freeze_backbone)
        c4, c8, c16, c32 = self.feature.channels
        cat4 = c4 + cfg.stem4_channels
        self.stem_2 = in_stem(3, cfg.stem2_channels)
        self.stem_4 = in_stem(cfg.stem2_channels, cfg.stem4_channels)
        self.match = MatchingDescriptor(cat4, cfg.match_channels)
        self.pixel_view_weight = PixelViewWeight(cfg.corr_groups, 16, cfg.depth_chunk)
        cc = cfg.cost_channels
        self.corr_stem = ConvNormAct(cfg.corr_groups, cc, 3, 1, 1, dim=3, norm="batch")
        self.corr_feature_att = FeatureAtt(cc, cat4)
        mca_channels = {}
        if cfg.mca:
            mca_channels.update({"8x": c8, "16x": c16})
        if cfg.camp:
            mca_channels["4x"] = cat4
        self.mccv = MotifChannelAttention(mca_channels, "v1.0", cfg.mca_windows) if mca_channels else None
        self.cost_agg = Hourglass3D(cc, (c8, c16, c32), 1)
        # Training-only upsampler of the initial estimate (upstream spx_4 -> spx_2 -> spx).
        self.spx_4 = in_stem(cat4, cfg.spx_channels, stride=1)
        self.init_upsampler = ContextUpsampler(cfg.spx_channels, cfg.stem2_channels, norm="instance")
        h4, h8, h16 = cfg.hidden_dims
        self.conv_hidden_1 = nn.Conv2d(cfg.num_depths, h4, 3, padding=1, stride=1)
        self.conv_hidden_2 = nn.Conv2d(h4, h8, 3, padding=1, stride=2)
        self.conv_hidden_4 = nn.Conv2d(h8, h16, 3, padding=1, stride=2)
        if cfg.update == "gru":
            self.update_block = MultiLevelGRUUpdate(cfg.hidden_dims, cfg.corr_channels)
            self.n_gates = 3
        else:
            self.update_block = MultiLevelLSTMUpdate(cfg.hidden_dims, cfg.corr_channels, cfg.cell_aliasing)
            self.n_gates = 4
        self.upsampler = ContextUpsampler(32, cfg.stem2_channels, norm="batch")
        self.REMP = REMP(3, 3, 32) if cfg.remp else None

    # ------------------------------------------------------------------ pieces
    def _view_features(self, img_n: torch.Tensor, full: bool):
        """``B x 3 x H x W`` -> (cat4, descriptors, [x8, x16, x32] or None, stem_2x or None)."""
        f = self.feature(img_n)
        stem_2x = self.stem_2(img_n)
        cat4 = torch.cat((f[0], self.stem_4(stem_2x)), 1)  # B x (c4 + s4) x H/4 x W/4
        desc = self.match(cat4)
        desc = desc / torch.norm(desc, 2, 1, True)
        if full:
            return cat4, desc, f, stem_2x
        return cat4, desc, f, None

    def _quarter_K(self, K: torch.Tensor) -> torch.Tensor:
        return scale_intrinsics(K, 0.25, 0.25, pixel_center=self.config.k_scaling == "pixel_center")

    def _reconstruction_error(self, images_n, intrinsics, cam_T_world, depth_up, weights):
        """REMP's E: view-weighted mean of (source warped by depth - reference), ``B x 3 x H x W``."""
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

    # ------------------------------------------------------------------ forward
    def forward(self, images: torch.Tensor, intrinsics: torch.Tensor, cam_T_world: torch.Tensor,
                depth_min: torch.Tensor, depth_max: torch.Tensor, iters: int | None = None, test_mode: bool = True,
                intermediates: dict | None = None):
        cfg = self.config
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
        iters = cfg.iters if iters is None else iters
        if iters < 1:
            raise MochaInputError(f"iters must be >= 1, got {iters}")
        rec = intermediates
        d_num = cfg.num_depths
        images_n = 2 * images - 1.0
        intrinsics = intrinsics.float()
        cam_T_world = cam_T_world.float()

        ref_cat4, ref_desc, ref_f, stem_2x = self._view_features(images_n[:, 0], full=True)
        K4 = self._quarter_K(intrinsics)
        P4 = None
        if cfg.sweep_matrices == "projection":
            P4 = torch.stack([projection_matrix(K4[:, v], cam_T_world[:, v]) for v in range(nv)], 1)  # B x V x 4 x 4
        depths = inverse_depth_hypotheses(depth_min.float(), depth_max.float(), d_num)  # B x D
        agg = ViewWeightedAggregation()
        weights = []
        if rec is not None:
            rec_f = [[x] for x in ref_f]
            rec_stem4 = [ref_cat4[:, ref_f[0].shape[1]:]]
            rec_desc, rec_corr = [ref_desc], []
        for v in range(1, nv):
            cat4, desc, f, _ = self._view_features(images_n[:, v], full=False)
            src_T_ref = relative_pose(cam_T_world[:, v], cam_T_world[:, 0])
            src_P_ref = None if P4 is None else P4[:, v] @ torch.linalg.inv(P4[:, 0])
            corr = plane_sweep_correlation(ref_desc, desc, K4[:, 0], K4[:, v], src_T_ref, depths, cfg.corr_groups,
                                           cfg.depth_chunk, src_P_ref)  # B x G x D x H/4 x W/4
            weight = self.pixel_view_weight(corr)  # B x 1 x H/4 x W/4
            agg.add(corr, weight)
            weights.append(weight)
            if rec is not None:
                for lst, x in zip(rec_f, f):
                    lst.append(x)
                rec_stem4.append(cat4[:, f[0].shape[1]:])
                rec_desc.append(desc)
                rec_corr.append(corr)
            del corr, desc, cat4, f
        cost = agg.result()  # B x G x D x H/4 x W/4
        del agg

        guide4 = ref_cat4
        guides = [ref_f[1], ref_f[2], ref_f[3]]
        if self.mccv is not None:
            maps = {"4x": ref_cat4, "8x": ref_f[1], "16x": ref_f[2]}
            mca = self.mccv({k: maps[k] for k in self.mccv.sw})
            if cfg.mca:
                guides = [mca["8x"], mca["16x"], ref_f[3]]
            if cfg.camp:
                guide4 = mca["4x"]
        volume = self.corr_feature_att(self.corr_stem(cost), guide4)  # B x 8 x D x H/4 x W/4
        geo = self.cost_agg(volume, guides)  # B x 1 x D x H/4 x W/4
        if rec is not None:
            rec["gev/corr_feature_att"] = volume
        del volume

        hidden = self.conv_hidden_1(geo.squeeze(1))
        hidden_2 = self.conv_hidden_2(hidden)
        hidden_4 = self.conv_hidden_4(hidden_2)
        state = self.update_block.init_state([torch.tanh(x) for x in (hidden, hidden_2, hidden_4)])
        # No context network in IGEV-MVS: the gate biases are zero (adding 0.0 leaves every value as is).
        gates = [(0.0,) * self.n_gates] * 3

        prob = F.softmax(geo.squeeze(1), dim=1)  # B x D x H/4 x W/4
        index = torch.arange(0, d_num, 1, device=prob.device).view(1, d_num, 1, 1).float()
        disp = torch.sum(index * prob, dim=1, keepdim=True)  # B x 1 x H/4 x W/4, hypothesis index

        init_up = None
        if rec is not None or not test_mode:
            spx_logits = self.init_upsampler.head(self.init_upsampler.conv2x(self.spx_4(ref_cat4), stem_2x))
            init_up = context_upsample(disp, F.softmax(spx_logits, 1)).unsqueeze(1) / (d_num - 1)
            if rec is not None:
                rec.update({"init/spx_logits": spx_logits, "init/disp_up": init_up})

        if rec is not None:
            rec.update({
                "input/depth_samples": depths[0],
                "feat/x4": torch.stack(rec_f[0], 1), "feat/x8": torch.stack(rec_f[1], 1),
                "feat/x16": torch.stack(rec_f[2], 1), "feat/x32": torch.stack(rec_f[3], 1),
                "feat/stem_2x_ref": stem_2x, "feat/stem_4x": torch.stack(rec_stem4, 1),
                "match/desc_norm": torch.stack(rec_desc, 1), "corr/per_view": torch.stack(rec_corr, 1),
                "corr/view_weight": torch.stack(weights, 1), "corr/cost_volume": cost,
                "gev/geo_volume": geo, "init/disp": disp,
                "init/net04": state["h"][0], "init/net08": state["h"][1], "init/net16": state["h"][2]})

        geo_lookup = GeometryEncodingVolume(geo.float(), cfg.corr_levels, cfg.corr_radius)
        cost_lookup = GeometryEncodingVolume(cost.float(), cfg.corr_levels, cfg.corr_radius)

        preds = []
        index_up = None
        for t in range(iters):
            disp = disp.detach()
            parts = []
            for g, c in zip(geo_lookup.lookup_levels(disp), cost_lookup.lookup_levels(disp)):
                parts += [g, c]
            corr = torch.cat(parts, dim=-1).permute(0, 3, 1, 2).contiguous()  # B x corr_channels x H/4 x W/4
            state, mask_feat, delta = self.update_block(state, gates, corr, disp)
            disp = disp + delta
            last = t == iters - 1
            if test_mode and not last and rec is None:
                continue
            spx_logits = self.upsampler.head(self.upsampler.conv2x(mask_feat, stem_2x))  # B x 9 x H x W
            index_up = context_upsample(disp, F.softmax(spx_logits, 1)).unsqueeze(1)  # B x 1 x H x W (index)
            if rec is not None:
                n = index_up / (d_num - 1)
                rec.update({f"iter{t + 1}/corr": corr, f"iter{t + 1}/delta": delta, f"iter{t + 1}/disp": disp,
                            f"iter{t + 1}/mask_feat_4": mask_feat, f"iter{t + 1}/disp_up": n,
                            f"iter{t + 1}/depth": index_to_depth(n, depth_min, depth_max),
                            f"iter{t + 1}/net04": state["h"][0], f"iter{t + 1}/net08": state["h"][1],
                            f"iter{t + 1}/net16": state["h"][2],
                            f"iter{t + 1}/spx_logits": spx_logits})
            if last and self.REMP is not None:
                depth_up = index_to_depth(index_up / (d_num - 1), depth_min, depth_max)
                error = self._reconstruction_error(images_n, intrinsics, cam_T_world, depth_up, weights)
                if rec is not None:
                    rec["remp/error"] = error
                index_up = index_up + self.REMP(index_up, error, images_n[:, 0])
            if not test_mode:
                preds.append(index_up / (d_num - 1))

        index_norm = index_up / (d_num - 1)
        confidence = F.interpolate(confidence_from_volume(prob, disp), size=(h, w), mode="bilinear",
                                   align_corners=False)
        out = {"index_norm": index_norm, "depth": index_to_depth(index_norm, depth_min, depth_max),
               "confidence": confidence}
        if not test_mode:
            out.update(init_index_norm=init_up, index_norm_iters=preds)
        return out


def build_mvs(config: MVSConfig) -> MochaMVS:
    """Build the head from its config (the only way the architecture is chosen)."""
    return MochaMVS(config)


def config_replace(config: MVSConfig, **changes) -> MVSConfig:
    """``dataclasses.replace`` for configs."""
    return dataclasses.replace(config, **changes)
