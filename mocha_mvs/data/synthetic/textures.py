"""Albedo of the synthetic surfaces: procedural solid textures and photographs, dense at every scale.

The images must teach matching, so no surface is left without texture at the scales a matching
cost sees (0.6 mm per pixel at the rig's 665 mm at 640x512, 2.4 mm at 160x128; windows of a few
pixels). Every material is a product of up to three layers, all functions of the 3-D surface point
(scene frame, mm; no UV maps, so no seams):

* a **base**: a coarse procedural pattern between two colours (fractal value noise, marble, 3-D
  checker, spots, stripes; 6-60 mm) or a **photograph** (kind ``photo``, ``photos.py``: one of
  scikit-image's bundled pictures, projected triplanarly at 0.08-1.5 mm per texel, with a random
  colour mapping: grey pictures through a random 3-colour ramp, colour pictures through a random
  channel permutation, hue rotation, saturation, contrast and gamma);
* for half of the procedural materials, a photo's luminance as a multiplicative layer;
* **detail**: multiplicative fractal noise, ``exp(fine * z)`` with ``z`` of unit standard deviation,
  octaves halving from ``detail_mm`` (12-48 mm) down to 0.25-0.5 mm with slowly decreasing
  amplitude, so the relative contrast is ``fine`` (0.3-0.55) wherever the octaves are resolved; its
  mean is divided out, so fading octaves do not change the mean albedo.

``uniform`` materials (nearly one colour, only mild detail: ``fine`` 0.05-0.1) are the weak-texture
hard case: about 3 % of the objects of the ``default`` profile (:data:`OBJECT_KIND_P`), 40 % in
``hard``. Some materials carry a strong specular lobe (view-dependent, so photo-consistency fails
there as on DTU's shiny objects); they have the same textured albedo underneath.

Anti-aliasing (``footprint`` = mm per pixel at the hit point): every noise octave fades in between
two and three footprints, the edges of spots widen with the footprint, and photos are mip-mapped
after their colour mapping (level ``log2(footprint / texel)``), so a texture renders the same
band-limited signal with the same mean at any image size instead of aliasing into speckle at
160x128.

Noise: value noise on a tileable 64^3 lattice of uniform random numbers, sampled trilinearly with
``grid_sample`` (one call for all octaves); each octave is rotated and shifted so lattice axes do
not line up between octaves.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from mocha_mvs.data.synthetic.photos import (
    PHOTO_NAMES,
    MipTexture,
    TriplanarMap,
    load_photo,
    mip_texture,
    random_triplanar,
    sample_triplanar,
)

__all__ = ["Material", "NoiseField", "KINDS", "OBJECT_KIND_P", "random_material", "albedo"]

KINDS = ("fbm", "marble", "checker", "spots", "stripes", "uniform", "photo")
# Kind probabilities of the objects (``random_material`` with kind=None); "uniform" stays rare.
OBJECT_KIND_P = (0.16, 0.11, 0.1, 0.12, 0.1, 0.03, 0.38)
LATTICE = 64
SMALLEST_MM = 0.25  # finest detail octave: sub-pixel even at DTU's full 1600x1200 (0.22 mm per pixel)
FBM_STD = 0.125  # standard deviation of ``NoiseField.fbm`` with all octaves resolved (measured, 5-8 octaves)
PHOTO_OVERLAY_P = 0.5


@dataclass(frozen=True)
class Material:
    """Appearance of one surface.

    Attributes:
        kind: one of :data:`KINDS`.
        color_a, color_b: linear RGB in [0, 1], the two ends of the pattern (and of a grey photo's ramp).
        scale_mm: wavelength of the coarse pattern.
        fine: relative contrast (standard deviation of log albedo) of the detail noise (0 = none).
        ks: specular weight (Blinn-Phong); above ~0.4 the surface looks shiny.
        shininess: Blinn-Phong exponent.
        seed: selects the noise lattice offsets and rotations, the photo placement and colour mapping.
        detail_mm: longest wavelength of the detail noise (its octaves halve down to 0.25-0.5 mm).
        detail_gain: amplitude ratio between successive detail octaves (1 = as strong at 0.25 mm as at
            ``detail_mm``).
        photo: a name of ``photos.PHOTO_NAMES``: the base of kind ``photo``, a luminance layer of the
            other kinds when ``photo_mix`` > 0; "" = none.
        photo_mix: strength of that luminance layer (0..1; kind ``photo`` ignores it).
    """

    kind: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale_mm: float
    fine: float
    ks: float
    shininess: float
    seed: int
    detail_mm: float = 16.0
    detail_gain: float = 0.85
    photo: str = ""
    photo_mix: float = 0.0


class NoiseField:
    """Tileable value noise; ``fbm`` sums octaves with footprint-based fading. Deterministic per seed."""

    def __init__(self, seed: int):
        rng = np.random.default_rng([seed, 0x7E7])
        lattice = rng.random((LATTICE, LATTICE, LATTICE), dtype=np.float32)
        # One extra wrapped sample per axis makes align_corners=True interpolation tile exactly.
        lattice = np.pad(lattice, ((0, 1), (0, 1), (0, 1)), mode="wrap")
        self._volume = torch.from_numpy(lattice)[None, None]  # 1 x 1 x (L+1) x (L+1) x (L+1)
        q, _ = np.linalg.qr(rng.normal(size=(16, 3, 3)))
        self._rotations_t = torch.from_numpy(q.astype(np.float32))  # 16 x 3 x 3 orthonormal
        self._offsets_t = torch.from_numpy(rng.uniform(0, LATTICE, size=(16, 3)).astype(np.float32))

    def sample(self, points: np.ndarray, wavelengths: list[float], salt: int = 0, first: int = 0) -> np.ndarray:
        """Raw noise in [0, 1] per octave.

        Args:
            points: N x 3 (mm).
            wavelengths: K lattice spacings in mm.
            first: octave index of ``wavelengths[0]`` (selects its rotation and offset).

        Returns:
            K x N float32.
        """
        j = [(first + k + 5 * salt) % 16 for k in range(len(wavelengths))]
        rot = self._rotations_t[j]  # K x 3 x 3
        off = self._offsets_t[j]  # K x 3
        inv_lam = torch.tensor([1.0 / lam for lam in wavelengths], dtype=torch.float32)
        p = torch.from_numpy(np.ascontiguousarray(points, dtype=np.float32))  # N x 3
        q = torch.einsum("kij,nj->kni", rot, p) * inv_lam[:, None, None] + off[:, None, :]  # K x N x 3
        grid = torch.remainder(q, float(LATTICE)) * (2.0 / LATTICE) - 1.0  # (x, y, z) -> (W, H, D)
        out = F.grid_sample(self._volume, grid.reshape(1, 1, len(wavelengths), -1, 3), mode="bilinear",
                            padding_mode="border", align_corners=True)
        return out.reshape(len(wavelengths), -1).numpy()

    def fbm(self, points: np.ndarray, footprint: np.ndarray, wavelengths: list[float], salt: int = 0,
            gain: float = 0.55, *, with_energy: bool = False) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Fractal sum centred on 0 (about [-0.5, 0.5]); octaves fade from full at three footprints to 0 at two.

        Args:
            points: N x 3 (mm).
            footprint: N (mm per pixel).
            wavelengths: octave wavelengths, coarse first.
            with_energy: also return, per point, the share of the full variance that the faded
                octaves keep (0..1; 1 where every octave is resolved).

        Returns:
            N float32, or (N, N) float32 with ``with_energy``.
        """
        n = points.shape[0]
        amp = (np.float32(gain) ** np.arange(len(wavelengths), dtype=np.float32))[:, None]
        norm = np.float32(2.0 / amp.sum())
        # Octaves below two footprints everywhere contribute exactly 0: skip sampling them.
        live = [k for k, lam in enumerate(wavelengths) if lam > 2.0 * float(footprint.min(initial=np.inf))]
        if not live:
            zero = np.zeros(n, dtype=np.float32)
            return (zero, zero.copy()) if with_energy else zero
        raw = self.sample(points, [wavelengths[k] for k in live], salt, first=live[0]) - np.float32(0.5)
        lam = np.asarray([wavelengths[k] for k in live], dtype=np.float32)[:, None]
        # 0 at two footprints (the sampling limit of lattice noise), full strength from three.
        fade = np.clip(lam / footprint.astype(np.float32)[None] - np.float32(2.0), 0.0, 1.0)
        value = (amp[live] * fade * raw).sum(axis=0) * norm
        if not with_energy:
            return value
        energy = ((amp[live] * fade) ** 2).sum(axis=0) / (amp**2).sum()
        return value, energy.astype(np.float32)


def _octaves(base: float, smallest: float = SMALLEST_MM) -> list[float]:
    out = [base]
    while out[-1] / 2.0 >= smallest and len(out) < 9:
        out.append(out[-1] / 2.0)
    return out


def _smoothstep(e0: float | np.ndarray, e1: float | np.ndarray, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _pattern(m: Material, noise: NoiseField, points: np.ndarray, footprint: np.ndarray, salt: int) -> np.ndarray:
    """The coarse procedural pattern, N values in [0, 1] between ``color_a`` and ``color_b``."""
    s = m.scale_mm
    if m.kind == "fbm":
        return 0.5 + 2.4 * noise.fbm(points, footprint, _octaves(s, 1.0), salt)
    if m.kind == "marble":
        turb = noise.fbm(points, footprint, _octaves(s, 1.0), salt)
        axis = np.array([0.6, 0.3, 0.74])
        phase = 2 * np.pi * (points @ axis) / s + 9.0 * turb
        # The band edges are blurred by the footprint: sin of a phase that changes faster than a
        # pixel averages to 0.
        blur = np.exp(-((2 * np.pi * footprint / s) ** 2) * 2.0)
        return 0.5 + 0.5 * np.sin(phase) * blur
    if m.kind == "checker":
        # A quarter-period-ish phase per axis: with none, sin(z) = 0 on the table (z = 0) and the
        # checker of a plane through the origin is flat grey.
        phase = np.random.default_rng([m.seed, 0xC4E]).uniform(0.15, 0.35, size=3) * s
        c = np.sin(np.pi * (points + phase) / (0.5 * s))  # N x 3
        v = c[:, 0] * c[:, 1] * c[:, 2]
        width = np.clip(np.pi * footprint / (0.5 * s), 1e-3, None)
        return np.clip(0.5 + 0.5 * v / np.clip(width, 0.05, None) * 0.15, 0.0, 1.0)
    if m.kind == "spots":
        n = noise.fbm(points, footprint, _octaves(s, 2.0)[:3], salt)
        # The edge is widened with the footprint (the noise changes by ~0.8 / s per mm), so it stays
        # about two pixels wide instead of aliasing at small image sizes.
        half = 0.035 + 0.8 * footprint / s
        return _smoothstep(0.085 - half, 0.085 + half, n)
    if m.kind == "stripes":
        phase = 2 * np.pi * points[:, 2] / s + 1.5 * noise.fbm(points, footprint, _octaves(4 * s, 8.0)[:3], salt)
        blur = np.exp(-((2 * np.pi * footprint / s) ** 2) * 2.0)
        return _smoothstep(-0.2, 0.2, np.sin(phase)) * blur + 0.5 * (1 - blur)
    if m.kind == "uniform":
        return 0.5 + 0.15 * noise.fbm(points, footprint, [s], salt)
    raise ValueError(f"unknown material kind {m.kind!r}")


def _hue_rotation(angle: float) -> np.ndarray:
    """3 x 3 rotation about the grey axis (1, 1, 1): a hue shift that keeps grey grey."""
    k = np.ones(3) / np.sqrt(3.0)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * (kx @ kx)


def _photo_colours(m: Material, x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Random colour mapping of photo values ``x`` (M x C, sRGB-encoded) to linear albedo, M x 3."""
    if x.shape[1] == 1:
        contrast, gamma = rng.uniform(0.8, 1.3), rng.uniform(0.7, 1.4)
        mid = np.asarray(_color(rng, 0.08, 0.4))
        g = np.clip(0.5 + (x[:, 0].astype(np.float64) - 0.5) * contrast, 0.0, 1.0) ** gamma
        a, b = np.asarray(m.color_a), np.asarray(m.color_b)
        lo = a[None] + (2.0 * g)[:, None] * (mid - a)[None]
        hi = mid[None] + (2.0 * g - 1.0)[:, None] * (b - mid)[None]
        return np.where((g < 0.5)[:, None], lo, hi)
    perm = np.eye(3)[rng.permutation(3)]
    hue = rng.uniform(-np.pi, np.pi) if rng.random() < 0.5 else rng.uniform(-0.3, 0.3)
    sat, contrast = rng.uniform(0.5, 1.3), rng.uniform(0.75, 1.3)
    gamma, gain = rng.uniform(1.8, 2.8), rng.uniform(0.35, 0.85)
    y = x.astype(np.float64) @ (_hue_rotation(hue) @ perm).T
    grey = y.mean(axis=1, keepdims=True)
    y = 0.5 + contrast * (grey + sat * (y - grey) - 0.5)
    return gain * np.clip(y, 0.0, 1.0) ** gamma


@functools.lru_cache(maxsize=16)
def _photo_texture(m: Material) -> tuple[MipTexture, TriplanarMap]:
    """The material's photo layer, mip-mapped after its colour mapping, and its placement.

    Mapping first and filtering second keeps the mean albedo independent of the image size (a
    gamma applied to blurred values would darken low resolutions). Cached: a scan's few photo
    materials are built once and shared by all views and threads.
    """
    rng = np.random.default_rng([m.seed, 0xF070])
    mapping = random_triplanar(rng)
    img = load_photo(m.photo)
    h, w, c = img.shape
    if m.kind == "photo":
        values = _photo_colours(m, img.reshape(-1, c), rng).astype(np.float32).reshape(h, w, 3)
    else:
        lum = img.mean(axis=2, dtype=np.float64)
        values = np.clip(1.0 + m.photo_mix * (lum / max(float(lum.mean()), 1e-3) - 1.0), 0.0, None)
        values = values.astype(np.float32)[..., None]
    return mip_texture(values), mapping


def albedo(material: Material, noise: NoiseField, points: np.ndarray, footprint: np.ndarray, *,
           normals: np.ndarray | None = None) -> np.ndarray:
    """Diffuse albedo of ``material`` at surface points.

    Args:
        points: N x 3 scene-frame positions (mm).
        footprint: N pixel footprints (mm).
        normals: N x 3 scene-frame unit normals (either sign), for the triplanar photo projection;
            None projects photos along z only (right for the table, stretched on steep faces).

    Returns:
        N x 3 linear RGB in [0, 1].
    """
    m = material
    salt = m.seed % 97
    if m.kind == "photo":
        tex, mapping = _photo_texture(m)
        rgb = sample_triplanar(tex, mapping, points, normals, footprint).astype(np.float64)
    else:
        t = _pattern(m, noise, points, footprint, salt)
        a = np.asarray(m.color_a)
        b = np.asarray(m.color_b)
        rgb = a[None] + np.clip(t, 0.0, 1.0)[:, None] * (b - a)[None]
        if m.photo and m.photo_mix > 0:
            tex, mapping = _photo_texture(m)
            rgb = rgb * sample_triplanar(tex, mapping, points, normals, footprint)
    if m.fine > 0:
        z, energy = noise.fbm(points, footprint, _octaves(m.detail_mm), salt + 1, gain=m.detail_gain,
                              with_energy=True)
        z = np.clip(z / np.float32(FBM_STD), -3.0, 3.0)
        # E[exp(f z)] = exp(f^2 var(z) / 2): dividing it out keeps the mean albedo the same whether the
        # octaves are resolved (large images) or faded (small ones).
        rgb = rgb * np.exp(m.fine * z - 0.5 * m.fine**2 * energy)[:, None]
    return np.clip(rgb, 0.0, 1.0)


def _color(rng: np.random.Generator, lo: float, hi: float) -> tuple[float, float, float]:
    hue_mix = rng.dirichlet([1.0, 1.0, 1.0])
    level = rng.uniform(lo, hi)
    c = level * (0.45 + 1.1 * hue_mix)
    return tuple(float(v) for v in np.clip(c, 0.0, 1.0))


def random_material(rng: np.random.Generator, kind: str | None = None, shiny: bool | None = None,
                    seed: int = 0) -> Material:
    """A random material; ``kind`` (with :data:`OBJECT_KIND_P`) and ``shiny`` are drawn when None."""
    if kind is None:
        kind = str(rng.choice(KINDS, p=OBJECT_KIND_P))
    if kind not in KINDS:
        raise ValueError(f"unknown material kind {kind!r}")
    if shiny is None:
        shiny = bool(rng.random() < 0.25)
    scale = {"fbm": rng.uniform(12, 40), "marble": rng.uniform(10, 30), "checker": rng.uniform(8, 25),
             "spots": rng.uniform(15, 40), "stripes": rng.uniform(6, 18), "uniform": rng.uniform(30, 60),
             "photo": 0.0}[kind]
    fine = float(rng.uniform(0.05, 0.1)) if kind == "uniform" else float(rng.uniform(0.3, 0.55))
    detail_mm = float(np.exp(rng.uniform(np.log(12.0), np.log(48.0))))
    detail_gain = float(rng.uniform(0.85, 1.0))
    a = _color(rng, 0.06, 0.3)
    b = _color(rng, 0.4, 0.8)
    if kind == "uniform":
        b = tuple(float(v) for v in np.clip(np.asarray(a) * 1.08 + 0.02, 0, 1))
    photo = str(PHOTO_NAMES[int(rng.integers(len(PHOTO_NAMES)))])
    overlay = float(rng.uniform(0.3, 0.7)) if rng.random() < PHOTO_OVERLAY_P else 0.0
    if kind == "uniform":
        photo_mix = 0.0
    elif kind == "photo":
        photo_mix = 1.0
    else:
        photo_mix = overlay
    ks = float(rng.uniform(0.5, 0.9)) if shiny else float(rng.uniform(0.0, 0.08))
    shininess = float(rng.uniform(40, 120)) if shiny else 10.0
    return Material(kind=kind, color_a=a, color_b=b, scale_mm=float(scale), fine=fine, ks=ks, shininess=shininess,
                    seed=int(seed), detail_mm=detail_mm, detail_gain=detail_gain,
                    photo=photo if photo_mix > 0 else "", photo_mix=photo_mix)
