"""Photographs as surface albedo: scikit-image's bundled pictures, mip-mapped and projected triplanarly.

Procedural noise alone has a narrow "look"; real photographs add edges, text, grain and structure at
every scale. The pictures are the ones scikit-image ships inside its package (``skimage/data/``),
read from disk on first use (nothing is downloaded, nothing is read at import). Only the names in
:data:`PHOTO_FILES` are used: an explicit allow-list, so the Middlebury Motorcycle pair that
``mocha demo --stereo`` evaluates on (also in ``skimage/data/``) can never become training texture.

Preparation (:func:`load_photo`, once per photo and process): CLAHE on the luminance, so large
smooth regions of a picture (sky, out-of-focus background) still carry local contrast, and a crop to
a multiple of 32 texels. ``textures.py`` maps a material's colours over the whole picture first and
then builds the mip-map pyramid (:func:`mip_texture`: ``cv2.pyrDown`` with mirrored borders, matching
the mirrored tiling below), so filtering averages albedo, and the mean albedo of a surface does not
depend on the image size.

Mapping without UVs (:func:`sample_triplanar`): the point is projected on the three coordinate
planes of the scene frame, each projection with its own in-plane rotation, mirror, offset and texel
size (mm per texel); the three samples are blended by ``|normal|^4``. Texture coordinates wrap by
mirroring (period two photo widths), so there is no seam anywhere. Anti-aliasing: the mip level is
``log2(footprint / texel)`` (trilinear between the two nearest levels), and beyond the smallest level
the texture fades to the photo's mean colour, as the noise octaves fade in ``textures.py``.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["PHOTO_FILES", "PHOTO_NAMES", "MipTexture", "TriplanarMap", "photo_dir", "load_photo", "mip_texture",
           "random_triplanar", "sample_triplanar"]

# Not used: motorcycle_* (the stereo evaluation pair), color (a smooth synthetic colour wheel),
# microaneurysms (102 x 102, low contrast), horse, logo, phantom, chessboards (binary or synthetic
# drawings), lfw_subset (25 x 25 faces), multipage*.tif and the animated GIF.
PHOTO_FILES: dict[str, str] = {
    "astronaut": "astronaut.png",
    "brick": "brick.png",
    "camera": "camera.png",
    "cell": "cell.png",
    "chelsea": "chelsea.png",
    "clock_motion": "clock_motion.png",
    "coffee": "coffee.png",
    "coins": "coins.png",
    "grass": "grass.png",
    "gravel": "gravel.png",
    "hubble_deep_field": "hubble_deep_field.jpg",
    "ihc": "ihc.png",
    "moon": "moon.png",
    "page": "page.png",
    "retina": "retina.jpg",
    "rocket": "rocket.jpg",
    "text": "text.png",
}
PHOTO_NAMES: tuple[str, ...] = tuple(PHOTO_FILES)
# (row0, row1, col0, col1): the fundus photograph is a disc on black; keep the square inside the disc.
_CROPS = {"retina": (223, 1183, 223, 1183)}
_MIN_LEVEL_TEXELS = 8
TEXEL_MM_RANGE = (0.08, 1.5)
BLEND_POWER = 4.0
_PLANE_AXES = ((1, 2), (0, 2), (0, 1))  # the two in-plane axes of the planes facing +-x, +-y, +-z


@dataclass(frozen=True)
class MipTexture:
    """An image ready for filtered sampling (built by :func:`mip_texture`).

    Attributes:
        atlas: the mip pyramid packed in one 1 x C x Ha x Wa tensor (level 0 on the left, the coarser
            levels stacked on its right), so one ``grid_sample`` call reads any mix of levels.
        rects: L x 4 float32 (x0, y0, width, height) of each level in the atlas, in texels.
        mean: C, the mean of the finest level (what the texture fades to beyond the coarsest level).
        width: texels across the finest level.
        aspect: width / height.
    """

    atlas: torch.Tensor
    rects: np.ndarray
    mean: np.ndarray
    width: int
    aspect: float

    @property
    def channels(self) -> int:
        return int(self.atlas.shape[1])

    @property
    def num_levels(self) -> int:
        return int(self.rects.shape[0])


@dataclass(frozen=True)
class TriplanarMap:
    """Per-plane placement of a photo (planes facing x, y, z of the scene frame).

    Attributes:
        angle: 3 in-plane rotations (radians).
        flip: 3 values +-1 (mirror the second texture axis).
        offset: 3 x 2 texture-coordinate offsets, in photo widths / heights.
        texel_mm: 3 texel sizes (mm per texel of the finest level).
    """

    angle: tuple[float, float, float]
    flip: tuple[float, float, float]
    offset: tuple[tuple[float, float], ...]
    texel_mm: tuple[float, float, float]


def photo_dir() -> str:
    """The ``skimage/data`` folder of the installed scikit-image."""
    try:
        import skimage.data
    except ImportError as e:  # a core dependency; only a broken install gets here
        raise ImportError("photo textures of `mocha synth` need scikit-image (pip install 'scikit-image>=0.21')") from e
    return os.path.dirname(os.path.abspath(skimage.data.__file__))


def _read(name: str) -> np.ndarray:
    import skimage.io

    path = os.path.join(photo_dir(), PHOTO_FILES[name])
    if not os.path.isfile(path):
        raise FileNotFoundError(f"photo texture {name!r}: {path} is missing from the scikit-image install")
    img = np.asarray(skimage.io.imread(path))
    if img.ndim == 3:
        img = img[..., :3]
    if img.dtype != np.uint8:  # every listed file is 8-bit today; CLAHE below needs 8 bits
        img = np.clip(np.round(img.astype(np.float64) / max(float(img.max()), 1e-9) * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


@functools.lru_cache(maxsize=len(PHOTO_FILES))
def load_photo(name: str) -> np.ndarray:
    """The prepared photo ``name``: H x W x C float32 in [0, 1], sRGB-encoded, C = 1 (grey) or 3.

    Read once per process; CLAHE on the luminance, cropped (centred) to multiples of 32 texels. The
    array is shared between callers: do not modify it.
    """
    if name not in PHOTO_FILES:
        raise KeyError(f"unknown photo {name!r}: expected one of {', '.join(PHOTO_NAMES)}")
    img = _read(name)
    if name in _CROPS:
        r0, r1, c0, c1 = _CROPS[name]
        img = img[r0:r1, c0:c1]
    clahe = cv2.createCLAHE(clipLimit=2.5, tileGridSize=(8, 8))
    if img.ndim == 2:
        img = clahe.apply(img)[..., None]
    else:
        lab = cv2.cvtColor(img, cv2.COLOR_RGB2LAB)
        lab[..., 0] = clahe.apply(np.ascontiguousarray(lab[..., 0]))
        img = cv2.cvtColor(lab, cv2.COLOR_LAB2RGB)
    h, w = (s - s % 32 for s in img.shape[:2])
    r0, c0 = (img.shape[0] - h) // 2, (img.shape[1] - w) // 2
    out = np.ascontiguousarray(img[r0:r0 + h, c0:c0 + w].astype(np.float32) / np.float32(255.0))
    out.setflags(write=False)
    return out


def mip_texture(image: np.ndarray) -> MipTexture:
    """Mip pyramid (``cv2.pyrDown`` with mirrored borders, as the tiling) of an H x W x C float32 image."""
    h, w = image.shape[:2]
    levels = [np.ascontiguousarray(image, dtype=np.float32).reshape(h, w, -1)]
    while min(levels[-1].shape[:2]) >= 2 * _MIN_LEVEL_TEXELS:
        down = cv2.pyrDown(levels[-1], borderType=cv2.BORDER_REFLECT)
        levels.append(down.reshape(down.shape[0], down.shape[1], -1))
    rects = [(0, 0, w, h)]
    y = 0
    for lev in levels[1:]:
        rects.append((w, y, lev.shape[1], lev.shape[0]))
        y += lev.shape[0]
    atlas = np.zeros((max(h, y), w + (levels[1].shape[1] if len(levels) > 1 else 0), levels[0].shape[2]),
                     dtype=np.float32)
    for lev, (x0, y0, lw, lh) in zip(levels, rects, strict=True):
        atlas[y0:y0 + lh, x0:x0 + lw] = lev
    mean = levels[0].reshape(-1, levels[0].shape[2]).mean(axis=0, dtype=np.float64)
    atlas_t = torch.from_numpy(np.ascontiguousarray(atlas.transpose(2, 0, 1)))[None]
    return MipTexture(atlas=atlas_t, rects=np.asarray(rects, dtype=np.float32), mean=mean,
                      width=int(w), aspect=float(w) / float(h))


def random_triplanar(rng: np.random.Generator) -> TriplanarMap:
    """Random placement; texel sizes log-uniform in :data:`TEXEL_MM_RANGE` (sub-pixel to tens of mm of detail)."""
    lo, hi = np.log(TEXEL_MM_RANGE[0]), np.log(TEXEL_MM_RANGE[1])
    angle = rng.uniform(0.0, 2.0 * np.pi, size=3)
    flip = np.where(rng.random(3) < 0.5, -1.0, 1.0)
    offset = rng.uniform(0.0, 2.0, size=(3, 2))
    texel = np.exp(rng.uniform(lo, hi, size=3))
    return TriplanarMap(angle=tuple(float(v) for v in angle), flip=tuple(float(v) for v in flip),
                        offset=tuple((float(a), float(b)) for a, b in offset),
                        texel_mm=tuple(float(v) for v in texel))


def _mirror(u: np.ndarray) -> np.ndarray:
    """Texture coordinate (in photo sizes) -> [0, 1], mirrored every photo size (so tiles meet seamlessly)."""
    return np.float32(1.0) - np.abs(np.remainder(u, np.float32(2.0)) - np.float32(1.0))


def _sample_mip(tex: MipTexture, u: np.ndarray, v: np.ndarray, lod: np.ndarray) -> np.ndarray:
    """Trilinear mip sample; ``u``, ``v`` in photo widths / heights, ``lod`` in levels. Returns M x C float32."""
    top = tex.num_levels  # "level" top = the mean colour
    lod = np.clip(lod, np.float32(0.0), np.float32(top))
    l0 = np.minimum(np.floor(lod).astype(np.int64), top - 1)
    frac = (lod - l0).astype(np.float32)[:, None]  # 1 on the last level: all mean colour
    lev = np.concatenate([l0, np.minimum(l0 + 1, top - 1)])
    x0, y0, rw, rh = (tex.rects[lev, k] for k in range(4))
    mu, mv = np.tile(_mirror(u), 2), np.tile(_mirror(v), 2)
    # Clamping to the outer texel centres reads each level exactly as border padding would, so levels
    # packed side by side never bleed into each other.
    x = x0 + np.clip(mu * rw, np.float32(0.5), rw - np.float32(0.5))
    y = y0 + np.clip(mv * rh, np.float32(0.5), rh - np.float32(0.5))
    ha, wa = tex.atlas.shape[2:]
    grid = np.stack([x * np.float32(2.0 / wa) - np.float32(1.0), y * np.float32(2.0 / ha) - np.float32(1.0)], axis=1)
    val = F.grid_sample(tex.atlas, torch.from_numpy(grid).reshape(1, 1, -1, 2), mode="bilinear",
                        padding_mode="border", align_corners=False)
    val = val.reshape(tex.channels, -1).numpy().T  # 2M x C
    m = len(u)
    upper = np.where((l0 + 1 >= top)[:, None], tex.mean.astype(np.float32)[None], val[m:])
    return val[:m] * (np.float32(1.0) - frac) + upper * frac


def sample_triplanar(tex: MipTexture, mapping: TriplanarMap, points: np.ndarray, normals: np.ndarray | None,
                     footprint: np.ndarray) -> np.ndarray:
    """Texture values at surface points, blended over the three planar projections.

    Args:
        tex: from :func:`mip_texture`.
        mapping: from :func:`random_triplanar`.
        points: N x 3 scene-frame positions (mm).
        normals: N x 3 unit normals (scene frame; the sign does not matter), or None for the
            projection along z alone.
        footprint: N pixel footprints (mm).

    Returns:
        N x C float32, filtered values of the texture.
    """
    n = points.shape[0]
    if normals is None:
        weights = np.zeros((n, 3), dtype=np.float32)
        weights[:, 2] = 1.0
    else:
        weights = np.abs(np.asarray(normals, dtype=np.float32)) ** np.float32(BLEND_POWER)
        weights /= np.maximum(weights.sum(axis=1, keepdims=True), np.float32(1e-12))
        # Planes with a few per cent of the weight change nothing visible; skipping them saves most
        # samples on flat faces and on the table.
        weights[weights < 0.03] = 0.0
        weights /= np.maximum(weights.sum(axis=1, keepdims=True), np.float32(1e-12))
    pts = np.asarray(points, dtype=np.float32)
    foot = np.asarray(footprint, dtype=np.float32)
    sels, us, vs, lods = [], [], [], []
    for k, (ia, ib) in enumerate(_PLANE_AXES):
        sel = np.flatnonzero(weights[:, k] > 0)
        c, s = np.float32(np.cos(mapping.angle[k])), np.float32(np.sin(mapping.angle[k]))
        a, b = pts[sel, ia], pts[sel, ib]
        texel = np.float32(mapping.texel_mm[k])
        span = texel * np.float32(tex.width)  # mm across the photo
        sels.append(sel)
        us.append((c * a - s * b) / span + np.float32(mapping.offset[k][0]))
        flip = np.float32(mapping.flip[k] * tex.aspect)  # v counts photo heights
        vs.append(flip * (s * a + c * b) / span + np.float32(mapping.offset[k][1]))
        lods.append(np.log2(np.maximum(foot[sel] / texel, np.float32(1e-6))))
    # One sampling call for the three planes (a grid_sample call has a fixed cost).
    val = _sample_mip(tex, np.concatenate(us), np.concatenate(vs), np.concatenate(lods))
    out = np.zeros((n, tex.channels), dtype=np.float32)
    start = 0
    for k, sel in enumerate(sels):
        out[sel] += weights[sel, k, None] * val[start:start + sel.size]
        start += sel.size
    return out
