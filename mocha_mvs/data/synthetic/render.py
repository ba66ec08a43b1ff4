"""Ray casting with Open3D: exact depth at pixel centres, and shaded images under 7 lights.

Depth is exact for the triangle meshes: one ray per pixel centre, ``d = K^-1 (x, y, 1)`` rotated to
the world, so the hit parameter ``t`` is the camera z (``docs/CONVENTIONS.md``), up to float32
rounding in Open3D (~1e-4 mm at 650 mm). 0 = nothing hit (the dark backdrop beyond the table).

Shading is Blinn-Phong with scene-fixed directional lamps (so the diffuse part is the same in every
view and the specular part moves with the camera, as on DTU's shiny objects), no cast shadows
(one shadow ray per lamp would cost 7x the rays), then an exposure gain, a 1/2.2 gamma, Gaussian
sensor noise and 8-bit quantisation. Silhouette and depth-discontinuity pixels are supersampled
2x2 (about 5 % of the pixels), so object boundaries are anti-aliased as in a downscaled photograph
while the GT depth stays the pixel-centre value. The albedo (``textures.py``) gets the hit points,
their footprints and their normals (for the triplanar photo projection).

Lights (DTU has 7 settings; index 3 has all lamps on and is the one the test set uses):
0 left lamp, 1 right lamp, 2 top lamp, 3 all four lamps, 4 left + top, 5 right + low, 6 low lamp
alone (dim); exposures differ by up to ~2x between settings. :data:`LIGHTS` holds the nominal
setups; each scan (the ``seed`` of :class:`Renderer`) varies them, deterministically, so a network
does not learn one fixed shading: every lamp direction is tilted by up to ``LAMP_JITTER_DEG`` (and
kept above the table), every lamp's intensity scaled by 0.6-1.4, the ambient level by 0.6-1.5, the
exposure of the whole scan by 0.5-1.6 (log-uniform) and that of each setting by another 0.85-1.15.
The lamps are the same in all 7 settings of a scan (physical lamps switched on and off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from mocha_mvs.data.synthetic.scene import Scene
from mocha_mvs.data.synthetic.textures import NoiseField, albedo

__all__ = ["LightSetup", "LIGHTS", "NUM_LIGHTS", "TEST_LIGHT", "Hits", "Renderer", "LightJitter",
           "LAMP_JITTER_DEG", "MIN_LAMP_ELEVATION"]


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


# Lamp directions (towards the lamp, scene frame: z up, the cameras face the scene from -y).
_LAMPS = {
    "left": _unit([-0.6, -0.55, 0.6]),
    "right": _unit([0.65, -0.5, 0.55]),
    "top": _unit([0.05, -0.15, 1.0]),
    "low": _unit([0.1, -0.95, 0.3]),
}


@dataclass(frozen=True)
class LightSetup:
    """One lighting condition: lamps (unit directions towards them, scene frame), their intensities,
    the ambient level and the exposure gain."""

    lamps: tuple[str, ...]
    intensities: tuple[float, ...]
    ambient: float
    exposure: float

    def directions(self) -> np.ndarray:
        """K x 3 unit vectors towards the nominal lamps (each :class:`Renderer` tilts them for its scan)."""
        return np.stack([_LAMPS[name] for name in self.lamps])


LIGHTS: tuple[LightSetup, ...] = (
    LightSetup(("left",), (0.9,), 0.18, 1.0),
    LightSetup(("right",), (0.9,), 0.18, 0.85),
    LightSetup(("top",), (0.85,), 0.2, 1.1),
    LightSetup(("left", "right", "top", "low"), (0.45, 0.45, 0.4, 0.3), 0.2, 0.95),
    LightSetup(("left", "top"), (0.6, 0.5), 0.15, 1.25),
    LightSetup(("right", "low"), (0.6, 0.45), 0.15, 0.8),
    LightSetup(("low",), (0.7,), 0.12, 0.6),
)
NUM_LIGHTS = len(LIGHTS)
TEST_LIGHT = 3
BACKGROUND = 0.004  # linear radiance of the backdrop (DTU's is nearly black)
SENSOR_NOISE = 1.0 / 255.0
SUBSAMPLE_OFFSETS = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))
EDGE_DEPTH_JUMP = 0.02  # relative depth step between 4-neighbours that counts as an occlusion edge
LAMP_JITTER_DEG = 30.0
MIN_LAMP_ELEVATION = 0.2  # sin of the lowest lamp elevation: a jittered lamp stays above the table


@dataclass(frozen=True, eq=False)
class LightJitter:
    """One scan's variation of the nominal :data:`LIGHTS` (drawn by :meth:`LightJitter.draw`).

    Attributes:
        directions: lamp name -> unit vector towards the (tilted) lamp, scene frame.
        gains: lamp name -> intensity factor.
        ambient: ambient factor.
        exposure: exposure factor of the whole scan.
        slot_exposure: NUM_LIGHTS exposure factors, one per setting of :data:`LIGHTS`.
    """

    directions: dict[str, np.ndarray]
    gains: dict[str, float]
    ambient: float
    exposure: float
    slot_exposure: tuple[float, ...]

    @staticmethod
    def draw(seed: int) -> LightJitter:
        """The variation of scan ``seed`` (a stream of its own: the noise lattice uses the same seed)."""
        rng = np.random.default_rng([seed, 0x11647])
        directions, gains = {}, {}
        for name in sorted(_LAMPS):
            d = _LAMPS[name]
            axis = np.cross(d, _unit(rng.normal(size=3)))
            axis = axis / max(float(np.linalg.norm(axis)), 1e-9)
            ang = np.radians(rng.uniform(0.0, LAMP_JITTER_DEG))
            # Rodrigues with axis _|_ d: d rotates by ang towards axis x d.
            t = _unit(d * np.cos(ang) + np.cross(axis, d) * np.sin(ang))
            if t[2] < MIN_LAMP_ELEVATION:  # lower it onto the lowest allowed elevation, same azimuth
                h = t[:2] / max(float(np.linalg.norm(t[:2])), 1e-9) * np.sqrt(1.0 - MIN_LAMP_ELEVATION**2)
                t = np.array([h[0], h[1], MIN_LAMP_ELEVATION])
            directions[name] = t
            gains[name] = float(rng.uniform(0.6, 1.4))
        ambient = float(rng.uniform(0.6, 1.5))
        exposure = float(np.exp(rng.uniform(np.log(0.5), np.log(1.6))))
        slot = tuple(float(v) for v in rng.uniform(0.85, 1.15, size=NUM_LIGHTS))
        return LightJitter(directions=directions, gains=gains, ambient=ambient, exposure=exposure,
                           slot_exposure=slot)

    def exposure_of(self, light: LightSetup) -> float:
        """The exposure gain of ``light`` in this scan (settings not in :data:`LIGHTS` get the scan factor only)."""
        slot = self.slot_exposure[LIGHTS.index(light)] if light in LIGHTS else 1.0
        return light.exposure * self.exposure * slot


@dataclass
class Hits:
    """Ray hits, N rays.

    Attributes:
        depth: N camera z (0 = miss).
        obj: N object index into ``scene.objects`` (-1 = miss).
        points: N x 3 hit points, scene frame.
        normals: N x 3 unit shading normals facing the camera, scene frame.
        to_camera: N x 3 unit vectors from the hit point to the camera, scene frame.
        footprint: N pixel footprints on the surface (mm).
    """

    depth: np.ndarray
    obj: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    to_camera: np.ndarray
    footprint: np.ndarray


class Renderer:
    """Casts rays into one :class:`Scene`; reusable for any camera and image size.

    ``seed`` (the generator passes the scan's scene seed) selects the noise lattice and this scan's
    lighting variation, :attr:`lights` (a :class:`LightJitter`).
    """

    def __init__(self, scene: Scene, seed: int = 0):
        self.scene = scene
        self.noise = NoiseField(seed)
        self.lights = LightJitter.draw(seed)
        self._rc = o3d.t.geometry.RaycastingScene()
        gids = []
        for ob in scene.objects:
            verts_world = scene.to_world(np.asarray(ob.mesh.vertices, dtype=np.float64))
            gids.append(int(self._rc.add_triangles(o3d.core.Tensor(verts_world.astype(np.float32)),
                                                   o3d.core.Tensor(np.asarray(ob.mesh.faces, dtype=np.uint32)))))
        # geometry id -> object index, with one extra slot (-1) that every miss (INVALID_ID) maps to.
        self._gid_lut = np.full(max(gids) + 2, -1, dtype=np.int64)
        self._gid_lut[gids] = np.arange(len(gids))
        self._faces = [np.asarray(ob.mesh.faces, dtype=np.int64) for ob in scene.objects]
        self._vnormals = [np.asarray(ob.mesh.vertex_normals, dtype=np.float64) if ob.smooth else None
                          for ob in scene.objects]
        self._fnormals = [np.asarray(ob.mesh.face_normals, dtype=np.float64) for ob in scene.objects]

    # ------------------------------------------------------------------ rays
    def trace(self, K: np.ndarray, cam_T_world: np.ndarray, xs: np.ndarray, ys: np.ndarray,
              need_shading: bool = True) -> Hits:
        """Cast rays through pixel coordinates.

        Args:
            K: 3 x 3; cam_T_world: 4 x 4.
            xs, ys: N pixel coordinates (x = column, y = row, integer = pixel centre).
            need_shading: also compute points, normals and footprints (not needed for depth only).
        """
        R = cam_T_world[:3, :3]
        center = -R.T @ cam_T_world[:3, 3]
        pix = np.stack([xs, ys, np.ones_like(xs)], axis=1).astype(np.float64)  # N x 3
        d_cam = pix @ np.linalg.inv(K).T  # z = 1, so t_hit is the camera depth
        d_world = d_cam @ R  # = (R^T d_cam^T)^T
        rays = np.concatenate([np.broadcast_to(center, d_world.shape), d_world], axis=1).astype(np.float32)
        ans = self._rc.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        gid = np.minimum(ans["geometry_ids"].numpy().astype(np.int64), len(self._gid_lut) - 1)
        obj = np.where(hit, self._gid_lut[gid], -1)
        depth = np.where(hit, t, 0.0)
        n = len(t)
        if not need_shading:
            z3 = np.zeros((n, 3))
            return Hits(depth, obj, z3, z3, z3, np.zeros(n))
        t_safe = np.where(hit, t, 0.0)
        p_world = center[None] + t_safe[:, None] * d_world.astype(np.float32).astype(np.float64)
        points = self.scene.to_scene(p_world)
        center_scene = self.scene.to_scene(center[None])[0]
        to_cam = center_scene[None] - points
        to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-9)
        normals = np.zeros((n, 3))
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        uv = ans["primitive_uvs"].numpy().astype(np.float64)
        for k in np.unique(obj[obj >= 0]):
            sel = obj == k
            f = prim[sel]
            if self._vnormals[k] is not None:
                tri = self._faces[k][f]  # M x 3 vertex ids
                u, v = uv[sel, 0:1], uv[sel, 1:2]
                vn = self._vnormals[k]
                normals[sel] = (1.0 - u - v) * vn[tri[:, 0]] + u * vn[tri[:, 1]] + v * vn[tri[:, 2]]
            else:
                normals[sel] = self._fnormals[k][f]
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-9)
        # Shade the side that faces the camera (thin plates are seen from both sides).
        normals *= np.where(np.sum(normals * to_cam, axis=1, keepdims=True) < 0, -1.0, 1.0)
        cos_view = np.clip(np.sum(normals * to_cam, axis=1), 0.2, 1.0)
        footprint = depth / K[0, 0] / cos_view
        return Hits(depth, obj, points, normals, to_cam, footprint)

    def depth_map(self, K: np.ndarray, cam_T_world: np.ndarray, width: int, height: int) -> np.ndarray:
        """H x W float32 GT depth at pixel centres (0 = miss)."""
        ys, xs = np.mgrid[0:height, 0:width]
        hits = self.trace(K, cam_T_world, xs.ravel().astype(np.float64), ys.ravel().astype(np.float64),
                          need_shading=False)
        return hits.depth.reshape(height, width).astype(np.float32)

    # ------------------------------------------------------------------ shading
    def radiance(self, hits: Hits, lights: tuple[LightSetup, ...]) -> np.ndarray:
        """Linear radiance (before exposure) per light.

        Returns:
            L x N x 3 float32.
        """
        jit = self.lights
        names = sorted({name for light in lights for name in light.lamps})
        dirs = np.stack([jit.directions[name] for name in names])  # J x 3
        # Each setup is a weighted sum of the same J lamps: shade each lamp once, mix per setup.
        weights = np.zeros((len(lights), len(names)))
        for li, light in enumerate(lights):
            for name, inten in zip(light.lamps, light.intensities, strict=True):
                weights[li, names.index(name)] = inten * jit.gains[name]
        ambient = np.array([light.ambient * jit.ambient for light in lights], dtype=np.float32)
        n = len(hits.depth)
        alb = np.zeros((n, 3), dtype=np.float32)
        ks = np.zeros(n, dtype=np.float32)
        spec_lamp = np.zeros((n, len(names)), dtype=np.float32)
        ndl = np.clip(hits.normals @ dirs.T, 0.0, None).astype(np.float32)  # N x J (0 for misses)
        for k in np.unique(hits.obj[hits.obj >= 0]):
            sel = np.flatnonzero(hits.obj == k)
            mat = self.scene.objects[k].material
            alb[sel] = albedo(mat, self.noise, hits.points[sel], hits.footprint[sel], normals=hits.normals[sel])
            if mat.ks > 0:
                half = hits.to_camera[sel][:, None, :] + dirs[None, :, :]  # M x J x 3
                half /= np.linalg.norm(half, axis=2, keepdims=True)
                ndh = np.clip(np.einsum("mc,mjc->mj", hits.normals[sel], half), 0.0, None)
                spec_lamp[sel] = ndh**mat.shininess * (ndl[sel] > 0)
                ks[sel] = mat.ks
        w32 = weights.astype(np.float32)
        diffuse = ambient[:, None] + w32 @ ndl.T  # L x N
        spec = (w32 @ spec_lamp.T) * ks[None]  # L x N
        out = alb[None] * diffuse[:, :, None] + spec[:, :, None]  # L x N x 3
        out[:, hits.obj < 0] = BACKGROUND
        return out

    def render(self, K: np.ndarray, cam_T_world: np.ndarray, width: int, height: int,
               lights: tuple[LightSetup, ...], rng: np.random.Generator) -> tuple[list[np.ndarray], np.ndarray]:
        """Images under each light and the GT depth of one view.

        Args:
            K: 3 x 3 for ``width x height``; cam_T_world: 4 x 4.
            lights: the light setups to render.
            rng: sensor noise source.

        Returns:
            (images, depth): ``len(lights)`` H x W x 3 uint8 RGB images and the H x W float32 depth.
        """
        ys, xs = np.mgrid[0:height, 0:width]
        xs = xs.ravel().astype(np.float64)
        ys = ys.ravel().astype(np.float64)
        hits = self.trace(K, cam_T_world, xs, ys)
        rad = self.radiance(hits, lights)  # L x HW x 3
        obj = hits.obj.reshape(height, width)
        depth = hits.depth.reshape(height, width)
        edge = np.zeros((height, width), dtype=bool)
        for a, b in (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                     ((slice(1, None), slice(None)), (slice(None, -1), slice(None)))):
            da, db = depth[a], depth[b]
            jump = (obj[a] != obj[b]) | (np.abs(da - db) > EDGE_DEPTH_JUMP * np.maximum(da, db))
            edge[a] |= jump
            edge[b] |= jump
        idx = np.flatnonzero(edge.ravel())
        if idx.size:
            acc = np.zeros((len(lights), idx.size, 3), dtype=np.float32)
            for ox, oy in SUBSAMPLE_OFFSETS:
                sub = self.trace(K, cam_T_world, xs[idx] + ox, ys[idx] + oy)
                acc += self.radiance(sub, lights)
            rad[:, idx] = acc / len(SUBSAMPLE_OFFSETS)
        images = []
        for li, light in enumerate(lights):
            val = np.clip(rad[li] * np.float32(self.lights.exposure_of(light)), 0.0, None) ** np.float32(1.0 / 2.2)
            val += rng.standard_normal(size=val.shape, dtype=np.float32) * np.float32(SENSOR_NOISE)
            img = np.round(np.clip(val, 0.0, 1.0) * 255.0).astype(np.uint8)
            images.append(img.reshape(height, width, 3))
        return images, depth.astype(np.float32)
