"""Appearance of the synthetic scenes: photo textures, anti-aliasing, texture density, lighting and exposure."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from mocha_mvs.data.synthetic import photos
from mocha_mvs.data.synthetic import textures as tx
from mocha_mvs.data.synthetic.generate import dataset_rig
from mocha_mvs.data.synthetic.render import LIGHTS, MIN_LAMP_ELEVATION, NUM_LIGHTS, TEST_LIGHT, Renderer
from mocha_mvs.data.synthetic.scene import MAX_HEIGHT_MM, OBJECT_RADIUS_MM, make_scene

SIZE = (320, 256)
SEED = 5
SCANS = (1, 2, 3, 4)
VIEWS = (0, 44)  # the top row (steep) and the bottom row (grazing table)


def _scene_seed(scan: int) -> int:  # as generate_scan derives it
    return int(np.random.SeedSequence([SEED, scan]).generate_state(1)[0])


def _local_std(img: np.ndarray) -> np.ndarray:
    g = img.astype(np.float32) @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    m = cv2.blur(g, (5, 5))
    return np.sqrt(np.clip(cv2.blur(g * g, (5, 5)) - m * m, 0.0, None))


@pytest.fixture(scope="module")
def renders():
    """(images of the 7 lights, GT depth) of 2 views of 4 default-profile scans at 320x256."""
    rig = dataset_rig(SIZE, 49, SEED)
    out = []
    for scan in SCANS:
        s = _scene_seed(scan)
        r = Renderer(make_scene(s, "default"), seed=s)
        for v in VIEWS:
            out.append(r.render(rig.K, rig.cam_T_world[v], *SIZE, LIGHTS, np.random.default_rng([SEED, scan, v])))
    return out


# ---------------------------------------------------------------------------------------------- photos
def test_photo_allow_list_never_holds_the_motorcycle_pair_and_every_photo_loads():
    assert photos.PHOTO_NAMES and len(set(photos.PHOTO_NAMES)) == len(photos.PHOTO_NAMES)
    for name, file in photos.PHOTO_FILES.items():
        assert "motorcycle" not in name.lower() and "motorcycle" not in file.lower()
    for name in photos.PHOTO_NAMES:
        img = photos.load_photo(name)
        assert img.dtype == np.float32 and img.ndim == 3 and img.shape[2] in (1, 3)
        assert min(img.shape[:2]) >= 128 and img.shape[0] % 32 == 0 and img.shape[1] % 32 == 0
        assert 0.0 <= img.min() and img.max() <= 1.0 and img.std() > 0.05, name


def _photo_material(photo: str, seed: int) -> tx.Material:
    m = tx.random_material(np.random.default_rng(seed), kind="photo", shiny=False, seed=seed)
    return dataclasses.replace(m, photo=photo)


def _plane(n: int, step: float) -> np.ndarray:
    c = (np.arange(n) + 0.5) * step - n * step / 2
    x, y = np.meshgrid(c, c)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def test_photo_material_is_deterministic_and_independent_of_the_caches():
    pts = np.random.default_rng(0).uniform(-60, 60, size=(5000, 3))
    normals = np.random.default_rng(1).normal(size=(5000, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    foot = np.full(5000, 0.6)
    for photo, seed in (("brick", 11), ("astronaut", 12)):
        m = _photo_material(photo, seed)
        first = tx.albedo(m, tx.NoiseField(3), pts, foot, normals=normals)
        tx._photo_texture.cache_clear()
        photos.load_photo.cache_clear()
        second = tx.albedo(m, tx.NoiseField(3), pts, foot, normals=normals)
        np.testing.assert_array_equal(first, second)
        assert first.shape == (5000, 3) and 0.0 <= first.min() and first.max() <= 1.0
        assert first.std(axis=0).min() > 0.02  # textured, not a flat colour
    # Whole renders with a photo table: two renderers of the same scene give the same bytes.
    seed = next(s for s in range(100) if make_scene(s).objects[0].material.kind == "photo")
    rig = dataset_rig((64, 48), 49, 0)
    a = Renderer(make_scene(seed), seed=seed).render(rig.K, rig.cam_T_world[3], 64, 48, LIGHTS,
                                                     np.random.default_rng(0))[0]
    b = Renderer(make_scene(seed), seed=seed).render(rig.K, rig.cam_T_world[3], 64, 48, LIGHTS,
                                                     np.random.default_rng(0))[0]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("kind, photo", [("photo", "gravel"), ("photo", "coffee"), ("fbm", "text"), ("spots", ""),
                                         ("checker", ""), ("stripes", "brick")])
def test_small_renders_keep_the_mean_albedo_and_do_not_alias(kind, photo):
    # One 96 x 96 mm patch of the table at 0.25 mm per pixel and at 2 mm per pixel (8x fewer pixels
    # across, as 1280x1024 vs 160x128). The coarse render keeps the mean albedo, and it is stable under
    # a half-pixel shift, unlike point sampling the same texture (aliasing: speckle that changes with
    # the sampling phase, so it would not match between views).
    base = tx.random_material(np.random.default_rng(7), kind=kind, shiny=False, seed=7)
    m = dataclasses.replace(base, photo=photo, photo_mix=1.0 if kind == "photo" else (0.6 if photo else 0.0))
    noise = tx.NoiseField(9)
    fine_pts, coarse_pts = _plane(384, 0.25), _plane(48, 2.0)
    shifted = coarse_pts + np.array([1.0, 1.0, 0.0])
    up = np.tile([0.0, 0.0, 1.0], (len(fine_pts), 1))

    def render(pts, foot):
        return tx.albedo(m, noise, pts, np.full(len(pts), foot), normals=up[: len(pts)])

    fine, coarse = render(fine_pts, 0.25), render(coarse_pts, 2.0)
    np.testing.assert_allclose(coarse.mean(axis=0), fine.mean(axis=0), rtol=0.05, atol=0.005)
    jitter_aa = np.sqrt(((coarse - render(shifted, 2.0)) ** 2).mean())
    jitter_point = np.sqrt(((render(coarse_pts, 0.25) - render(shifted, 0.25)) ** 2).mean())
    assert jitter_aa < 0.6 * jitter_point, f"{kind}/{photo}: filtered {jitter_aa:.4f}, point-sampled {jitter_point:.4f}"


# ---------------------------------------------------------------------------------------------- materials, scenes
def test_materials_carry_texture_and_uniform_ones_are_rare():
    rng = np.random.default_rng(0)
    mats = [tx.random_material(rng, seed=k) for k in range(4000)]
    kinds = [m.kind for m in mats]
    assert kinds.count("uniform") / len(mats) <= 0.05
    assert kinds.count("photo") / len(mats) >= 0.25
    assert all(m.fine >= 0.05 for m in mats)  # shiny and uniform ones too
    assert all(m.fine >= 0.3 for m in mats if m.kind != "uniform")
    assert all(not m.photo.lower().startswith("motorcycle") for m in mats)
    grounds = [make_scene(s).objects[0].material for s in range(20)]
    assert all(g.kind in ("photo", "fbm", "marble", "checker") and g.fine >= 0.3 for g in grounds)
    assert any(g.kind == "photo" for g in grounds)


def test_default_scenes_vary_and_stay_inside_the_workspace():
    counts, heights = [], []
    for s in range(30):
        scene = make_scene(s)
        counts.append(len(scene.objects) - 1)
        for ob in scene.objects[1:]:
            v = ob.mesh.vertices
            assert np.hypot(v[:, 0], v[:, 1]).max() <= OBJECT_RADIUS_MM + 1e-6
            assert v[:, 2].max() <= MAX_HEIGHT_MM + 1e-6
            heights.append(float(np.ptp(v[:, 2])))
    assert min(counts) <= 3 and max(counts) >= 8
    assert np.quantile(heights, 0.1) < 30 and np.quantile(heights, 0.9) > 90


# ---------------------------------------------------------------------------------------------- rendered images
def test_rendered_scans_have_matchable_texture_almost_everywhere(renders):
    # Local 5x5 grey-level std above 2 levels (sensor noise alone gives ~0.6) on the object and table
    # pixels, away from silhouettes. The previous generator reached 0.77 on average (0.39 in its worst
    # view) with its large flat blotches.
    shares = []
    for images, depth in renders:
        valid = cv2.erode((depth > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        shares.append(float((_local_std(images[TEST_LIGHT])[valid] > 2.0).mean()))
    assert np.mean(shares) >= 0.9 and min(shares) >= 0.8, [round(s, 3) for s in shares]


def test_exposure_keeps_images_mostly_unclipped(renders):
    sat, means = [], []
    for images, depth in renders:
        for img in images:
            sat.append(float(((img == 0) | (img == 255)).mean()))
            means.append(float(img[depth > 0].mean()))
    assert np.mean(sat) < 0.02 and max(sat) < 0.15
    assert 60 < np.mean(means) < 160 and min(means) > 15 and max(means) < 230


def test_lighting_varies_per_scan_deterministically():
    scene = make_scene(3)
    a, b, c = Renderer(scene, seed=1).lights, Renderer(scene, seed=1).lights, Renderer(scene, seed=2).lights
    assert all(np.array_equal(a.directions[k], b.directions[k]) for k in a.directions)
    assert a.gains == b.gains and a.exposure == b.exposure and a.slot_exposure == b.slot_exposure
    assert a.exposure != c.exposure and a.gains != c.gains
    assert len(a.slot_exposure) == NUM_LIGHTS
    for jit in (a, c):
        assert 0.5 <= jit.exposure <= 1.6 and all(0.6 <= g <= 1.4 for g in jit.gains.values())
        for d in jit.directions.values():
            assert abs(np.linalg.norm(d) - 1.0) < 1e-9 and d[2] >= MIN_LAMP_ELEVATION - 1e-9
    moved = [np.degrees(np.arccos(np.clip(a.directions[k] @ c.directions[k], -1, 1))) for k in a.directions]
    assert max(moved) > 5.0
    # The test light's exposure is the nominal one times the scan's and the slot's factors.
    light = LIGHTS[TEST_LIGHT]
    assert a.exposure_of(light) == pytest.approx(light.exposure * a.exposure * a.slot_exposure[TEST_LIGHT])
