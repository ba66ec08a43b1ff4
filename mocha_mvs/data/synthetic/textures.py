"""Procedural solid textures: albedo as a function of the 3-D surface point (scene frame, mm).

Solid textures need no UV maps, so any mesh is textured without seams. Each material mixes a coarse
pattern (tens of mm) with fine detail (a few mm down to 0.25 mm); some are nearly uniform (weakly
textured, the hard case for matching) and some carry a strong specular lobe (view-dependent, so
photo-consistency fails there as on DTU's shiny objects).

Anti-aliasing: every noise octave is faded out once its wavelength drops below two pixel footprints
(``footprint`` = mm per pixel at the hit point), so a texture renders the same band-limited signal at
any image size instead of aliasing into random speckle at 96x72.

Noise: value noise on a tileable 64^3 lattice of uniform random numbers, sampled trilinearly with
``grid_sample`` (one call for all octaves); each octave is rotated and shifted so lattice axes do
not line up between octaves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

__all__ = ["Material", "NoiseField", "KINDS", "random_material", "albedo"]

KINDS = ("fbm", "marble", "checker", "spots", "stripes", "uniform")
LATTICE = 64
FINE_WAVELENGTHS_MM = (4.0, 2.0, 1.0, 0.5, 0.25)


@dataclass(frozen=True)
class Material:
    """Appearance of one surface.

    Attributes:
        kind: one of :data:`KINDS`.
        color_a, color_b: linear RGB in [0, 1], the two ends of the pattern.
        scale_mm: wavelength of the coarse pattern.
        fine: amplitude of the fine-detail noise (0 = none).
        ks: specular weight (Blinn-Phong); above ~0.4 the surface looks shiny.
        shininess: Blinn-Phong exponent.
        seed: selects the noise lattice offsets and rotations.
    """

    kind: str
    color_a: tuple[float, float, float]
    color_b: tuple[float, float, float]
    scale_mm: float
    fine: float
    ks: float
    shininess: float
    seed: int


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
            gain: float = 0.55) -> np.ndarray:
        """Fractal sum centred on 0 (about [-0.5, 0.5]); octaves below two footprints fade to 0.

        Args:
            points: N x 3 (mm).
            footprint: N (mm per pixel).
            wavelengths: octave wavelengths, coarse first.

        Returns:
            N float64.
        """
        amp = (np.float32(gain) ** np.arange(len(wavelengths), dtype=np.float32))[:, None]
        norm = np.float32(2.0 / amp.sum())
        # Octaves below two footprints everywhere contribute exactly 0: skip sampling them.
        live = [k for k, lam in enumerate(wavelengths) if lam > 2.0 * float(footprint.min(initial=np.inf))]
        if not live:
            return np.zeros(points.shape[0], dtype=np.float32)
        raw = self.sample(points, [wavelengths[k] for k in live], salt, first=live[0]) - np.float32(0.5)
        lam = np.asarray([wavelengths[k] for k in live], dtype=np.float32)[:, None]
        fade = np.clip(lam / (np.float32(2.0) * footprint.astype(np.float32)[None]) - np.float32(1.0), 0.0, 1.0)
        return (amp[live] * fade * raw).sum(axis=0) * norm


def _octaves(base: float, smallest: float = 0.25) -> list[float]:
    out = [base]
    while out[-1] / 2.0 >= smallest and len(out) < 9:
        out.append(out[-1] / 2.0)
    return out


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def albedo(material: Material, noise: NoiseField, points: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Diffuse albedo of ``material`` at surface points.

    Args:
        points: N x 3 scene-frame positions (mm).
        footprint: N pixel footprints (mm).

    Returns:
        N x 3 linear RGB in [0, 1].
    """
    m = material
    salt = m.seed % 97
    s = m.scale_mm
    if m.kind == "fbm":
        t = 0.5 + 2.4 * noise.fbm(points, footprint, _octaves(s, 1.0), salt)
    elif m.kind == "marble":
        turb = noise.fbm(points, footprint, _octaves(s, 1.0), salt)
        axis = np.array([0.6, 0.3, 0.74])
        phase = 2 * np.pi * (points @ axis) / s + 9.0 * turb
        # The band edges are blurred by the footprint: sin of a phase that changes faster than a
        # pixel averages to 0.
        blur = np.exp(-((2 * np.pi * footprint / s) ** 2) * 2.0)
        t = 0.5 + 0.5 * np.sin(phase) * blur
    elif m.kind == "checker":
        c = np.sin(np.pi * points / (0.5 * s))  # N x 3
        v = c[:, 0] * c[:, 1] * c[:, 2]
        width = np.clip(np.pi * footprint / (0.5 * s), 1e-3, None)
        t = np.clip(0.5 + 0.5 * v / np.clip(width, 0.05, None) * 0.15, 0.0, 1.0)
    elif m.kind == "spots":
        n = noise.fbm(points, footprint, _octaves(s, 2.0)[:3], salt)
        t = _smoothstep(0.05, 0.12, n)
    elif m.kind == "stripes":
        phase = 2 * np.pi * points[:, 2] / s + 1.5 * noise.fbm(points, footprint, _octaves(4 * s, 8.0)[:3], salt)
        blur = np.exp(-((2 * np.pi * footprint / s) ** 2) * 2.0)
        t = _smoothstep(-0.2, 0.2, np.sin(phase)) * blur + 0.5 * (1 - blur)
    elif m.kind == "uniform":
        t = 0.5 + 0.15 * noise.fbm(points, footprint, [s], salt)
    else:
        raise ValueError(f"unknown material kind {m.kind!r}")
    a = np.asarray(m.color_a)
    b = np.asarray(m.color_b)
    rgb = a[None] + np.clip(t, 0.0, 1.0)[:, None] * (b - a)[None]
    if m.fine > 0:
        fine = noise.fbm(points, footprint, list(FINE_WAVELENGTHS_MM), salt + 1, gain=0.8)
        rgb = rgb * (1.0 + m.fine * 2.0 * fine)[:, None]
    return np.clip(rgb, 0.0, 1.0)


def _color(rng: np.random.Generator, lo: float, hi: float) -> tuple[float, float, float]:
    hue_mix = rng.dirichlet([1.0, 1.0, 1.0])
    level = rng.uniform(lo, hi)
    c = level * (0.45 + 1.1 * hue_mix)
    return tuple(float(v) for v in np.clip(c, 0.0, 1.0))


def random_material(rng: np.random.Generator, kind: str | None = None, shiny: bool | None = None,
                    seed: int = 0) -> Material:
    """A random material; ``kind`` and ``shiny`` are drawn when None."""
    if kind is None:
        kind = str(rng.choice(KINDS, p=[0.25, 0.15, 0.12, 0.18, 0.12, 0.18]))
    if shiny is None:
        shiny = bool(rng.random() < 0.25)
    scale = {"fbm": rng.uniform(12, 40), "marble": rng.uniform(10, 30), "checker": rng.uniform(8, 25),
             "spots": rng.uniform(15, 40), "stripes": rng.uniform(6, 18), "uniform": rng.uniform(30, 60)}[kind]
    fine = 0.0 if kind == "uniform" else float(rng.uniform(0.08, 0.3))
    a = _color(rng, 0.03, 0.25)
    b = _color(rng, 0.5, 0.95)
    if kind == "uniform":
        b = tuple(float(v) for v in np.clip(np.asarray(a) * 1.08 + 0.02, 0, 1))
    ks = float(rng.uniform(0.5, 0.9)) if shiny else float(rng.uniform(0.0, 0.08))
    shininess = float(rng.uniform(40, 120)) if shiny else 10.0
    return Material(kind=kind, color_a=a, color_b=b, scale_mm=float(scale), fine=fine, ks=ks,
                    shininess=shininess, seed=int(seed))
