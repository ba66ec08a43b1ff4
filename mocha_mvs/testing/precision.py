"""The mixed-precision probe on the real DTU rig: what must come out of autocast as float32, and how
far half precision may move the bundled models' estimates.

``dtu`` is a folder in the layout of ``shared/data/dtu_scan24`` (``pair.txt``, ``cams_full/``,
``quarter/images/``), ``cones`` one of ``shared/data/middlebury_v2_4pairs/cones``. The rig is view 0
of scan 24 and its two best sources with K at the 1600x1152 test size (the IGEV-MVS test resize of
1600x1200, plain K scaling as there), where float16 overflows and bfloat16 is off by pixels without
the float32 islands of :mod:`mocha_core.precision`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mocha_core import geometry as G
from mocha_core.lookup import AllPairsCorrelation, GeometryEncodingVolume
from mocha_core.plane_sweep import plane_sweep_correlation
from mocha_mvs.io import read_cam, read_image, read_pair
from mocha_mvs.stereo import official_disp_warp

__all__ = ["FULL_W", "FULL_H", "NET_W", "NET_H", "MVS_DEPTH_MM", "STEREO_DISP_PX", "Rig", "camera_maths", "warps",
           "lookups", "resize", "mvs_batch", "stereo_batch", "error_stats", "within"]

FULL_W, FULL_H = 1600, 1152
NET_W, NET_H = 96, 64  # the networks' probe size (multiples of 32, REMP's 16)
STEREO_W, STEREO_H = 1248, 384  # KITTI's size, for the stereo warps

# Bounds on |estimate - float32's estimate| under autocast. The geometry is exact (camera maths,
# warps and lookups are float32), but the convolutions still run in half precision, as they should:
# float16 keeps 11 significant bits and bfloat16 8, so features, cost volumes and the updates' deltas
# move and the estimates with them (bfloat16 5 to 15 times as far). Each bound is the value measured
# on the CPU with one thread plus a margin of 1.4x to 1.8x for other half-precision kernels, e.g. for
# mvs-tiny-synth float16 0.177 / 0.030 mm (max / median) -> 0.25 / 0.05 mm and bfloat16
# 0.962 / 0.155 mm -> 1.5 / 0.25 mm, against 4.7 to 20 mm between neighbouring planes of the
# 48-plane sweep (before the float32 islands: float16 1.74 / 0.22 mm, bfloat16 10.2 / 1.71 mm).
MVS_DEPTH_MM = {torch.float16: {"max": 0.25, "median": 0.05},
                torch.bfloat16: {"max": 1.5, "median": 0.25}}
# stereo-tiny-synth on cones at 96x64: float16 0.049 / 0.0015 px, bfloat16 0.360 / 0.021 px (before
# the float32 islands the disparity came out in half precision, off by 0.107 / 0.025 and 0.799 / 0.198 px).
STEREO_DISP_PX = {torch.float16: {"max": 0.075, "median": 0.0025},
                  torch.bfloat16: {"max": 0.5, "median": 0.03}}


class Rig:
    """View 0 of scan 24 and its two best sources (pair.txt): ``K`` V x 3 x 3 at 1600x1152, ``K1200``
    at 1600x1200, ``T`` V x 4 x 4 world-to-camera (mm), and view 0's depth range; tensors on ``device``."""

    def __init__(self, dtu: str | Path, device: str | torch.device = "cpu"):
        dtu = Path(dtu)
        self.device = torch.device(device)
        self.views = [0] + read_pair(dtu / "pair.txt", num_views=49).sources_of(0)[:2]
        cams = [read_cam(dtu / "cams_full" / f"{v:08d}_cam.txt") for v in self.views]
        self.K1200 = torch.as_tensor(np.stack([c.K for c in cams]), dtype=torch.float32, device=self.device)
        self.K = G.scale_intrinsics(self.K1200, 1.0, FULL_H / 1200, pixel_center=False)
        self.T = torch.as_tensor(np.stack([c.cam_T_world for c in cams]), dtype=torch.float32, device=self.device)
        self.depth_min, self.depth_max = cams[0].depth_range()

    def pairs(self, K: torch.Tensor):
        """Source-major pairs for batched warps: ``K_src, K_ref`` (V-1) x 3 x 3 and ``src_T_ref``."""
        n = K.shape[0] - 1
        return K[1:], K[:1].expand(n, 3, 3), G.relative_pose(self.T[1:], self.T[:1].expand(n, 4, 4))

    def crop4_intrinsics(self) -> torch.Tensor:
        """K at 1/4 of MVSNet's 640x512 training crop (1600x1200 -> 800x600 -> rows 44:556, cols 80:720)."""
        return G.scale_intrinsics(G.crop_intrinsics(G.scale_intrinsics(self.K1200, 0.5, 0.5), 80, 44), 0.25, 0.25)


def camera_maths(rig: Rig) -> dict[str, torch.Tensor]:
    """Every camera computation of the heads on the rig, at full scale and at 1/4 of the 640x512 crop."""
    K4 = G.scale_intrinsics(rig.K, 0.25, 0.25)
    P4 = G.projection_matrix(K4, rig.T)
    K_src, K_ref, src_T_ref = rig.pairs(rig.K)
    depth = torch.full((2, 1, 4, 5), 600.0, device=rig.device)
    range_min, range_max = (torch.tensor([v], device=rig.device) for v in (rig.depth_min, rig.depth_max))
    return {"P": G.projection_matrix(rig.K, rig.T), "P_crop4": G.projection_matrix(rig.crop4_intrinsics(), rig.T),
            "src_P_ref": G.relative_projection(P4[1:], P4[:1].expand(2, 4, 4)), "src_T_ref": src_T_ref,
            "ref_T_world": G.invert_pose(rig.T[:1]), "F": G.fundamental_matrix(K_ref, K_src, src_T_ref),
            "reproject": torch.cat(G.reproject_depth(depth, K_ref, K_src, src_T_ref), 1),
            "depths": G.inverse_depth_hypotheses(range_min, range_max, 48)}


def warps(rig: Rig, dtype: torch.dtype, reference: bool, scale: int = 1) -> dict[str, torch.Tensor]:
    """Every warp of the heads, of source features rounded to ``dtype`` (what autocast's convolutions
    give), passed as they are or, for the ``reference``, as float32. Full size (1600x1152 for the MVS
    warps, 1248x384 for the stereo ones) divided by ``scale``; the camera maths stay at full scale."""
    g = torch.Generator().manual_seed(0)
    w, h, sw, sh = FULL_W // scale, FULL_H // scale, STEREO_W // scale, STEREO_H // scale
    K = G.scale_intrinsics(rig.K, 1 / scale, 1 / scale, pixel_center=False)
    K4 = G.scale_intrinsics(K, 0.25, 0.25, pixel_center=False)
    K_src4, K_ref4, src_T_ref = rig.pairs(K4)
    P4 = G.projection_matrix(K4, rig.T)
    depths = G.inverse_depth_hypotheses(torch.full((2,), rig.depth_min, device=rig.device),
                                        torch.full((2,), rig.depth_max, device=rig.device), 8)
    feat = torch.randn(2, 4, h // 4, w // 4, generator=g).to(dtype)
    feat = (feat.float() if reference else feat).to(rig.device)
    rows = torch.linspace(0.3, 0.7, h).view(1, 1, h, 1)
    depth = (rig.depth_min + (rig.depth_max - rig.depth_min) * rows).expand(2, 1, h, w).to(rig.device)
    image = torch.rand(2, 3, h, w, generator=g).to(rig.device)
    right = torch.rand(1, 3, sh, sw, generator=g).to(rig.device)
    disp = torch.linspace(0.0, 190.0 / scale, sw).view(1, 1, 1, sw).expand(1, 1, sh, sw).to(rig.device)
    return {"sweep_pose": G.plane_sweep_warp(feat, K_src4, K_ref4, src_T_ref, depths),
            "sweep_projection": G.plane_sweep_warp(feat, K_src4, K_ref4, src_T_ref, depths,
                                                   src_P_ref=G.relative_projection(P4[1:], P4[:1].expand(2, 4, 4))),
            "remp_depth_warp": G.warp_by_depth(image, K[1:], K[:1].expand(2, 3, 3), src_T_ref, depth)[0],
            "stereo_warp": G.stereo_warp(right, disp)[0], "stereo_remp_warp": official_disp_warp(right, disp)}


def lookups(rig: Rig, dtype: torch.dtype, reference: bool) -> list[torch.Tensor]:
    """The correlation pyramids and lookups of both heads and the plane-sweep correlation, of features
    rounded to ``dtype``, passed as they are or, for the ``reference``, as float32."""
    g = torch.Generator().manual_seed(0)
    fl, fr = (torch.randn(1, 32, 24, 40, generator=g).to(dtype) for _ in range(2))
    disp = (torch.rand(1, 1, 24, 40, generator=g) * 30).to(rig.device)
    volume = torch.randn(1, 4, 12, 24, 40, generator=g).to(dtype)
    K_src, K_ref, src_T_ref = rig.pairs(rig.crop4_intrinsics())
    ref_desc, src_desc = (torch.randn(2, 16, 128, 160, generator=g).to(dtype) for _ in range(2))
    depths = G.inverse_depth_hypotheses(torch.full((2,), rig.depth_min, device=rig.device),
                                        torch.full((2,), rig.depth_max, device=rig.device), 8)

    def cast(x: torch.Tensor) -> torch.Tensor:
        return (x.float() if reference else x).to(rig.device)

    corr = AllPairsCorrelation(cast(fl), cast(fr), levels=2, radius=4)
    geo = GeometryEncodingVolume(cast(volume), levels=2, radius=4)
    sweep = plane_sweep_correlation(cast(ref_desc), cast(src_desc), K_ref, K_src, src_T_ref, depths)
    return [*corr.pyramid, *corr.lookup_levels(disp), *geo.lookup_levels(disp / 3), sweep]


def resize(image: np.ndarray, height: int, width: int) -> torch.Tensor:
    """``H x W x 3`` uint8 -> ``3 x height x width`` float in [0, 255] (antialiased bilinear)."""
    x = torch.as_tensor(image).permute(2, 0, 1)[None].float()
    return F.interpolate(x, size=(height, width), mode="bilinear", align_corners=False, antialias=True)[0]


def mvs_batch(rig: Rig, dtu: str | Path) -> dict[str, torch.Tensor]:
    """The real views at NET_W x NET_H (from the 400x300 quarter images) with K scaled to that size,
    as a training batch of one (a constant depth map; the probe compares estimates, not errors)."""
    images = torch.stack([resize(read_image(Path(dtu) / "quarter" / "images" / f"{v:08d}.png"), NET_H, NET_W) / 255
                          for v in rig.views])
    K = G.scale_intrinsics(rig.K1200.cpu(), NET_W / 1600, NET_H / 1200)
    depth = torch.full((1, 1, NET_H, NET_W), 0.5 * (rig.depth_min + rig.depth_max))
    batch = {"images": images[None], "intrinsics": K[None], "cam_T_world": rig.T.cpu()[None],
             "depth_min": torch.tensor([rig.depth_min], dtype=torch.float64),
             "depth_max": torch.tensor([rig.depth_max], dtype=torch.float64),
             "depth": depth, "mask": torch.ones_like(depth, dtype=torch.bool)}
    return {k: v.to(rig.device) for k, v in batch.items()}


def stereo_batch(cones: str | Path, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Middlebury cones (rows 37:337 of 450x375) at NET_W x NET_H, disparity scaled with the width."""
    cones = Path(cones)
    left, right = (resize(read_image(cones / name)[37:337], NET_H, NET_W)[None] for name in ("im2.png", "im6.png"))
    disp = torch.as_tensor(read_image(cones / "disp2.png")[37:337, :, 0]).float()[None, None] / 4
    disp = F.interpolate(disp, size=(NET_H, NET_W), mode="nearest") * (NET_W / 450)
    batch = {"left": left, "right": right, "disp": disp, "valid": (disp > 0).float()}
    return {k: v.to(device) for k, v in batch.items()}


def error_stats(got: torch.Tensor, ref: torch.Tensor) -> dict[str, float]:
    """max and median of |got - ref| (float64)."""
    err = (got.double() - ref.double()).abs()
    return {"max": float(err.max()), "median": float(err.median())}


def within(stats: dict[str, float], bounds: dict[str, float]) -> bool:
    """Whether every statistic of ``bounds`` is at most its bound."""
    return all(stats[k] <= bounds[k] for k in bounds)
