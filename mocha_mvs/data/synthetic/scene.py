"""Procedural scenes: several objects of varied shape standing on a textured ground plane.

Scene frame: z up, the ground is the plane z = 0 (a 600 x 600 mm square, the "table"), objects stand
inside a disc of radius 110 mm around the origin and reach up to 150 mm. The DTU structured-light
scanner only saw the table near the object, so the ground-truth surface (STL) covers the ground
only within ``SCAN_HALF_WIDTH_MM`` of the origin (see ``evalgt.py``).

World frame: ``WORLD_T_SCENE`` is a fixed rigid transform chosen so the world frame looks like
DTU's (cameras near the origin, the object about 650 mm away along +z, a table normal that is not an
axis), so code that assumes z-up or an axis-aligned ground is caught.

Profiles: ``default`` (2-10 mixed objects, each scaled by its own log-uniform factor 0.5-1.6, so the
depth range and the amount of occlusion vary from scan to scan; a quarter shiny, about 3 % nearly
uniform) and ``hard`` (3-4 objects plus thin rods, a thin ring and a thin plate, with 40 % uniform
and 40 % shiny surfaces). Every object stays inside the workspace (``OBJECT_RADIUS_MM``,
``MAX_HEIGHT_MM``), which the rig's depth range is computed from.

The table is always densely textured: a photograph (half of the scans) or a procedural pattern
with strong detail, never large flat patches (see ``textures.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

from mocha_mvs.data.synthetic.textures import Material, random_material
from mocha_mvs.errors import MochaInputError

__all__ = ["SceneObject", "Scene", "make_scene", "PROFILES", "WORLD_T_SCENE", "TARGET_SCENE", "GROUND_HALF_MM",
           "OBJECT_RADIUS_MM", "SCAN_HALF_WIDTH_MM", "MAX_HEIGHT_MM"]

PROFILES = ("default", "hard")
GROUND_HALF_MM = 300.0
OBJECT_RADIUS_MM = 110.0
SCAN_HALF_WIDTH_MM = 140.0
MAX_HEIGHT_MM = 150.0
TARGET_SCENE = np.array([0.0, 0.0, 40.0])
SIZE_SCALE = 1.35  # the base sizes below, scaled so the objects fill about half of DTU's field of view
OBJECT_SCALE_RANGE = (0.5, 1.6)  # per-object factor on SIZE_SCALE, log-uniform
DEFAULT_COUNT = (2, 10)  # objects of the default profile, inclusive
GROUND_KINDS = ("photo", "fbm", "marble", "checker")
GROUND_KIND_P = (0.5, 0.25, 0.125, 0.125)
SINK_MM = 0.5  # objects sink slightly into the ground so no hairline gap shows under them


def _rotation_xyz(deg_x: float, deg_y: float, deg_z: float) -> np.ndarray:
    ax, ay, az = np.radians([deg_x, deg_y, deg_z])
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _world_T_scene() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _rotation_xyz(-145.0, 6.0, 20.0)
    T[:3, 3] = [-25.0, -15.0, 640.0]
    return T


WORLD_T_SCENE = _world_T_scene()


@dataclass
class SceneObject:
    """One mesh with its material.

    Attributes:
        name: shape name (``sphere``, ``box``, ...; ``ground`` for the table).
        mesh: triangle mesh in the scene frame (mm).
        material: its appearance.
        smooth: interpolate vertex normals when shading (curved shapes); flat faces otherwise.
    """

    name: str
    mesh: trimesh.Trimesh
    material: Material
    smooth: bool


@dataclass
class Scene:
    """Ground plus objects; ``objects[0]`` is the ground."""

    objects: list[SceneObject]
    world_T_scene: np.ndarray = field(default_factory=lambda: WORLD_T_SCENE.copy())
    profile: str = "default"

    @property
    def scene_T_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_T_scene)

    def to_world(self, points_scene: np.ndarray) -> np.ndarray:
        """N x 3 scene-frame points -> world frame."""
        return points_scene @ self.world_T_scene[:3, :3].T + self.world_T_scene[:3, 3]

    def to_scene(self, points_world: np.ndarray) -> np.ndarray:
        """N x 3 world points -> scene frame."""
        T = self.scene_T_world
        return points_world @ T[:3, :3].T + T[:3, 3]


def _ground(rng: np.random.Generator, seed: int) -> SceneObject:
    h = GROUND_HALF_MM
    verts = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    # No "spots" (flat patches tens of mm wide) and no "uniform": the table fills most of every image.
    kind = str(rng.choice(GROUND_KINDS, p=GROUND_KIND_P))
    material = random_material(rng, kind=kind, shiny=False, seed=seed)
    return SceneObject("ground", trimesh.Trimesh(verts, faces, process=False), material, smooth=False)


def _blob(rng: np.random.Generator, radius: float) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    d = m.vertices.copy()
    bump = np.zeros(len(d))
    for _ in range(5):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        bump += rng.uniform(0.04, 0.12) * np.sin(rng.uniform(1.5, 4.0) * (d @ axis) + rng.uniform(0, 2 * np.pi))
    m.vertices = d * (radius * (1.0 + bump))[:, None]
    return m


def _shape(rng: np.random.Generator, name: str, *, scale: float = 1.0) -> tuple[trimesh.Trimesh, bool]:
    """A mesh centred near the origin (before placement) and whether it is smooth-shaded.

    ``scale`` multiplies ``SIZE_SCALE`` (thin shapes keep their size: their thickness is the point).
    """
    mesh, smooth = _base_shape(rng, name)
    if name not in _THIN:
        mesh.apply_scale(SIZE_SCALE * scale)
    return mesh, smooth


def _base_shape(rng: np.random.Generator, name: str) -> tuple[trimesh.Trimesh, bool]:
    if name == "sphere":
        return trimesh.creation.icosphere(subdivisions=4, radius=rng.uniform(18, 40)), True
    if name == "ellipsoid":
        m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
        m.apply_scale(rng.uniform([15, 15, 20], [40, 30, 50]))
        return m, True
    if name == "blob":
        return _blob(rng, rng.uniform(20, 40)), True
    if name == "box":
        return trimesh.creation.box(extents=rng.uniform([20, 20, 15], [70, 60, 90])), False
    if name == "cylinder":
        return trimesh.creation.cylinder(radius=rng.uniform(10, 30), height=rng.uniform(20, 110), sections=72), False
    if name == "cone":
        m = trimesh.creation.cone(radius=rng.uniform(15, 35), height=rng.uniform(30, 100), sections=72)
        return m, False
    if name == "capsule":
        return trimesh.creation.capsule(height=rng.uniform(20, 70), radius=rng.uniform(10, 22), count=[48, 48]), True
    if name == "torus":
        major = rng.uniform(20, 35)
        return trimesh.creation.torus(major_radius=major, minor_radius=rng.uniform(5, 0.45 * major),
                                      major_sections=96, minor_sections=32), True
    if name == "rod":
        return trimesh.creation.cylinder(radius=rng.uniform(0.8, 2.5), height=rng.uniform(60, 120), sections=24), False
    if name == "ring":
        return trimesh.creation.torus(major_radius=rng.uniform(25, 40), minor_radius=rng.uniform(1.0, 2.5),
                                      major_sections=128, minor_sections=12), True
    if name == "plate":
        return trimesh.creation.box(extents=[rng.uniform(40, 80), rng.uniform(1.0, 2.5), rng.uniform(40, 80)]), False
    raise ValueError(f"unknown shape {name!r}")


_SOLID = ("sphere", "ellipsoid", "blob", "box", "cylinder", "cone", "capsule", "torus")
_THIN = ("rod", "ring", "plate")


def _random_rotation(rng: np.random.Generator, name: str) -> np.ndarray:
    yaw = rng.uniform(0, 360)
    if name in ("torus", "ring"):
        # Standing up or tilted shows the hole; lying flat hides it.
        return _rotation_xyz(rng.uniform(60, 90), 0.0, yaw)
    if name in ("rod", "cone", "cylinder", "capsule", "box", "plate"):
        return _rotation_xyz(rng.uniform(-25, 25) if name == "rod" else 0.0, 0.0, yaw)
    return _rotation_xyz(rng.uniform(-40, 40), rng.uniform(-40, 40), yaw)


def make_scene(seed: int, profile: str = "default") -> Scene:
    """A random scene, deterministic for (seed, profile).

    Args:
        seed: scene seed (the generator passes one per scan).
        profile: ``default`` or ``hard``.
    """
    if profile not in PROFILES:
        raise MochaInputError(f"unknown --profile {profile!r}: expected one of {', '.join(PROFILES)}")
    rng = np.random.default_rng([seed, 0x5CE])
    # Materials draw from a stream of their own, so appearance changes never move the geometry.
    mat_rng = np.random.default_rng([seed, 0x3A7E])
    objects = [_ground(mat_rng, seed * 100)]
    hard = profile == "hard"
    n_solid = int(rng.integers(3, 5)) if hard else int(rng.integers(DEFAULT_COUNT[0], DEFAULT_COUNT[1] + 1))
    names = [str(rng.choice(_SOLID)) for _ in range(n_solid)]
    if hard:
        # Thin structures first: they define the profile, and placing them into the still empty disc
        # means a crowded disc shrinks or drops a solid instead of them.
        names = ["rod", "rod", str(rng.choice(["ring", "plate"])), "plate"] + names
    lo, hi = np.log(OBJECT_SCALE_RANGE[0]), np.log(OBJECT_SCALE_RANGE[1])
    scales = [1.0 if hard else float(np.exp(rng.uniform(lo, hi))) for _ in names]
    placed: list[tuple[np.ndarray, float]] = []
    for k, name in enumerate(names):
        mesh, smooth = _shape(rng, name, scale=scales[k])
        mesh.apply_transform(np.block([[_random_rotation(rng, name), np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]]))
        if mesh.bounds[1, 2] - mesh.bounds[0, 2] > MAX_HEIGHT_MM:
            mesh.apply_scale(MAX_HEIGHT_MM / (mesh.bounds[1, 2] - mesh.bounds[0, 2]))
        xy = mesh.vertices[:, :2] - mesh.vertices[:, :2].mean(axis=0)
        mesh.apply_translation([-mesh.vertices[:, 0].mean(), -mesh.vertices[:, 1].mean(), 0.0])
        footprint = float(np.linalg.norm(xy, axis=1).max())
        if footprint > OBJECT_RADIUS_MM * 0.8:
            mesh.apply_scale(OBJECT_RADIUS_MM * 0.8 / footprint)
            footprint = OBJECT_RADIUS_MM * 0.8
        pos = None
        for _ in range(4):  # no free spot: shrink the object and try again
            for _ in range(60):
                cand = rng.uniform(-OBJECT_RADIUS_MM, OBJECT_RADIUS_MM, size=2)
                if np.linalg.norm(cand) + footprint <= OBJECT_RADIUS_MM and all(
                        np.linalg.norm(cand - p) > footprint + r + 3.0 for p, r in placed):
                    pos = cand
                    break
            if pos is not None:
                break
            mesh.apply_scale(0.75)
            footprint *= 0.75
        if pos is None:
            continue
        placed.append((pos, footprint))
        mesh.apply_translation([pos[0], pos[1], -mesh.bounds[0, 2] - SINK_MM])
        shiny = bool(mat_rng.random() < (0.4 if hard else 0.25))
        kind = "uniform" if (hard and mat_rng.random() < 0.4) else None
        material = random_material(mat_rng, kind=kind, shiny=shiny, seed=seed * 100 + k + 1)
        objects.append(SceneObject(name, mesh, material, smooth))
    return Scene(objects=objects, profile=profile)
