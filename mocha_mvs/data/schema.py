"""The one schema every multi-view dataset item follows, and its validation.

An item is a dict of tensors (so the default collate stacks a batch):

==================  ======================  ==========================================================
key                 shape / dtype           meaning
==================  ======================  ==========================================================
``images``          V x 3 x H x W float32   RGB in [0, 1]; view 0 is the reference
``intrinsics``      V x 3 x 3 float32       K of each view at H x W (pixel centres at integers)
``cam_T_world``     V x 4 x 4 float32       world-to-camera extrinsics (scene units, mm on DTU)
``depth_min``       () float32              nearest depth hypothesis of the reference view
``depth_max``       () float32              farthest depth hypothesis
``view_ids``        V int64                 view ids in the scan (reference first)
``depth``           1 x H x W float32       reference GT depth, 0 = invalid (training/validation only)
``mask``            1 x H x W bool          where ``depth`` is valid (training/validation only)
==================  ======================  ==========================================================

Non-tensor metadata (``scan``, ``light``) travels in ``item["meta"]``, a dict of str/int.
"""

from __future__ import annotations

import torch

from mocha_mvs.errors import MochaInputError

__all__ = ["validate_item", "REQUIRED_KEYS", "SUPERVISION_KEYS"]

REQUIRED_KEYS = ("images", "intrinsics", "cam_T_world", "depth_min", "depth_max", "view_ids")
SUPERVISION_KEYS = ("depth", "mask")


def validate_item(item: dict, where: str = "dataset item") -> dict:
    """Check an item against the schema; return it unchanged or raise :class:`MochaInputError`.

    Args:
        item: the dict a dataset returns.
        where: a name for the message (e.g. ``"scan1 view 3 light 2"``).
    """

    def fail(msg: str):
        raise MochaInputError(f"{where}: {msg}")

    for key in REQUIRED_KEYS:
        if key not in item:
            fail(f"missing key {key!r}")
    images = item["images"]
    if images.dim() != 4 or images.shape[1] != 3 or images.dtype != torch.float32:
        fail(f"images must be V x 3 x H x W float32, got {tuple(images.shape)} {images.dtype}")
    v, _, h, w = images.shape
    if v < 2:
        fail(f"need a reference and at least one source view, got V={v}")
    if not torch.isfinite(images).all() or images.min() < 0 or images.max() > 1:
        fail("images must be finite and within [0, 1]")
    shapes = {"intrinsics": (v, 3, 3), "cam_T_world": (v, 4, 4), "depth_min": (), "depth_max": (), "view_ids": (v,)}
    for key, shape in shapes.items():
        if tuple(item[key].shape) != shape:
            fail(f"{key} must have shape {shape}, got {tuple(item[key].shape)}")
    K = item["intrinsics"]
    if not (K[:, 0, 0] > 0).all() or not (K[:, 1, 1] > 0).all():
        fail("focal lengths must be positive")
    if not ((K[:, 0, 2] > 0) & (K[:, 0, 2] < w) & (K[:, 1, 2] > 0) & (K[:, 1, 2] < h)).all():
        fail(f"a principal point lies outside the {w}x{h} image: K is not at the image's resolution")
    R = item["cam_T_world"][:, :3, :3].double()
    eye = torch.eye(3, dtype=torch.float64).expand_as(R)
    if not torch.allclose(R @ R.transpose(1, 2), eye, atol=1e-3):
        fail("an extrinsic rotation is not orthonormal")
    lo, hi = float(item["depth_min"]), float(item["depth_max"])
    if not (0 < lo < hi):
        fail(f"need 0 < depth_min < depth_max, got {lo}, {hi}")
    if "depth" in item:
        depth, mask = item["depth"], item.get("mask")
        if tuple(depth.shape) != (1, h, w) or depth.dtype != torch.float32:
            fail(f"depth must be 1 x {h} x {w} float32, got {tuple(depth.shape)} {depth.dtype}")
        if mask is None or tuple(mask.shape) != (1, h, w) or mask.dtype != torch.bool:
            fail(f"mask must be 1 x {h} x {w} bool")
        if not torch.isfinite(depth).all() or (depth < 0).any():
            fail("depth must be finite and non-negative")
        if (mask & (depth <= 0)).any():
            fail("mask marks pixels whose depth is 0 as valid")
    return item
