"""Round trips of every file format, and the clear error of each malformed input."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from mocha_mvs.errors import MochaFormatError, MochaInputError
from mocha_mvs.io import (
    CamFile,
    DepthLine,
    ViewPairs,
    read_cam,
    read_image,
    read_mask,
    read_pair,
    read_pfm,
    read_ply,
    write_cam,
    write_image,
    write_pair,
    write_pfm,
    write_ply,
)
from mocha_mvs.io.atomic import atomic_open
from mocha_mvs.io.scan import find_scan

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DTU = SHARED / "data" / "dtu_scan24"

GOOD_CAM = """extrinsic
0.970263 0.00747983 0.241939 -191.02
-0.0147429 0.999493 0.0282234 3.28832
-0.241605 -0.030951 0.969881 22.5401
0.0 0.0 0.0 1.0

intrinsic
2892.33 0.0 823.205
0.0 2883.18 619.071
0.0 0.0 1.0

{depth}
"""


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _random_cam(rng, line: DepthLine) -> CamFile:
    T = np.eye(4)
    T[:3, :3] = _rotation(rng)
    T[:3, 3] = rng.normal(size=3) * 100
    K = np.array([[rng.uniform(300, 3000), 0, rng.uniform(100, 800)], [0, rng.uniform(300, 3000),
                  rng.uniform(100, 600)], [0, 0, 1]])
    extra = {
        DepthLine.NONE: {},
        DepthLine.MIN_INTERVAL: dict(depth_min=425.0, depth_interval=2.5),
        DepthLine.MIN_MAX: dict(depth_min=425.0, depth_max=935.0),
        DepthLine.MIN_INTERVAL_NUM_MAX: dict(depth_min=0.367867, depth_interval=0.00391897, depth_num=730,
                                             depth_max=3.22871),
    }[line]
    return CamFile(K=K, cam_T_world=T, depth_line=line, **extra)


# --- round trips -------------------------------------------------------------------------------

@pytest.mark.parametrize("line", list(DepthLine))
def test_cam_round_trip(tmp_path, line):
    rng = np.random.default_rng(3)
    cam = _random_cam(rng, line)
    write_cam(tmp_path / "c_cam.txt", cam)
    back = read_cam(tmp_path / "c_cam.txt", expect_depth_line=line)
    np.testing.assert_allclose(back.K, cam.K, rtol=1e-9)
    np.testing.assert_allclose(back.cam_T_world, cam.cam_T_world, rtol=1e-9, atol=1e-9)
    assert back.depth_line == line
    for name in ("depth_min", "depth_interval", "depth_num", "depth_max"):
        a, b = getattr(back, name), getattr(cam, name)
        assert (a is None and b is None) or a == pytest.approx(b, rel=1e-9)


def test_cam_depth_line_variants_are_explicit(tmp_path):
    p = tmp_path / "c_cam.txt"
    p.write_text(GOOD_CAM.format(depth="425.0 2.5"))
    cam = read_cam(p)
    assert cam.depth_line == DepthLine.MIN_INTERVAL
    assert cam.depth_range(cam_num_planes=192) == pytest.approx((425.0, 425.0 + 2.5 * 191))
    assert cam.depth_range(cam_num_planes=192, interval_scale=1.06)[1] == pytest.approx(425.0 + 2.5 * 1.06 * 191)
    p.write_text(GOOD_CAM.format(depth="425.0 935.0"))
    assert read_cam(p).depth_line == DepthLine.MIN_MAX
    assert read_cam(p).depth_range() == (425.0, 935.0)
    p.write_text(GOOD_CAM.format(depth="0.367867 0.00391897 730 3.22871"))
    cam = read_cam(p)
    assert cam.depth_line == DepthLine.MIN_INTERVAL_NUM_MAX and cam.depth_num == 730
    assert cam.depth_range() == (0.367867, 3.22871)
    p.write_text(GOOD_CAM.format(depth=""))
    assert read_cam(p).depth_line == DepthLine.NONE


def test_cam_centre_is_minus_rt_t(tmp_path):
    p = tmp_path / "c_cam.txt"
    p.write_text(GOOD_CAM.format(depth="425 935"))
    cam = read_cam(p)
    centre = cam.center_world
    # The file rounds R to 6 decimals, so R R^T = I only to ~1e-6: the centre is exact to ~1e-3 mm.
    assert np.allclose(cam.R @ centre + cam.t, 0, atol=1e-3)


def test_pair_round_trip(tmp_path):
    pairs = ViewPairs(refs=[0, 1, 2], sources=[[1, 2], [2, 0], [0]], scores=[[10.5, 3.25], [7.0, 1.0], [2.0]])
    write_pair(tmp_path / "pair.txt", pairs)
    back = read_pair(tmp_path / "pair.txt", num_views=3)
    assert back.refs == pairs.refs and back.sources == pairs.sources
    np.testing.assert_allclose(np.concatenate(back.scores), np.concatenate(pairs.scores))
    assert back.sources_of(1) == [2, 0]


@pytest.mark.parametrize("shape", [(7, 5), (6, 9, 3)])
@pytest.mark.parametrize("little_endian", [True, False])
def test_pfm_round_trip(tmp_path, shape, little_endian):
    rng = np.random.default_rng(0)
    data = rng.normal(size=shape).astype(np.float32) * 1000
    write_pfm(tmp_path / "d.pfm", data, little_endian=little_endian)
    back = read_pfm(tmp_path / "d.pfm")
    assert back.dtype == np.float32 and back.shape == shape
    np.testing.assert_array_equal(back, data)


def test_pfm_rows_are_stored_bottom_up(tmp_path):
    data = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], dtype=np.float32)  # 3 rows, row 0 = top
    write_pfm(tmp_path / "d.pfm", data)
    raw = (tmp_path / "d.pfm").read_bytes()
    header = b"Pf\n2 3\n-1.0\n"
    assert raw.startswith(header)
    first_stored_row = np.frombuffer(raw[len(header):len(header) + 8], dtype="<f4")
    np.testing.assert_array_equal(first_stored_row, [5.0, 6.0])


def test_pfm_reads_big_endian_file_written_by_hand(tmp_path):
    data = np.arange(6, dtype=np.float32).reshape(2, 3)
    (tmp_path / "b.pfm").write_bytes(b"Pf\n3 2\n1.000000\n" + np.flipud(data).astype(">f4").tobytes())
    np.testing.assert_array_equal(read_pfm(tmp_path / "b.pfm"), data)


@pytest.mark.parametrize("with_extra", [False, True])
def test_ply_round_trip(tmp_path, with_extra):
    rng = np.random.default_rng(1)
    n = 1000
    xyz = rng.normal(size=(n, 3)).astype(np.float32) * 100
    rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    normals = rng.normal(size=(n, 3)).astype(np.float32) if with_extra else None
    conf = rng.uniform(size=n).astype(np.float32) if with_extra else None
    write_ply(tmp_path / "p.ply", xyz, rgb=rgb, normals=normals, confidence=conf)
    assert (tmp_path / "p.ply").read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    cloud = read_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(cloud.rgb, rgb)
    if with_extra:
        np.testing.assert_array_equal(cloud.normals, normals)
        np.testing.assert_array_equal(cloud.confidence, conf)
    else:
        assert cloud.normals is None and cloud.confidence is None


def test_ply_opens_in_open3d(tmp_path):
    import open3d as o3d

    xyz = np.random.default_rng(2).normal(size=(50, 3)).astype(np.float32)
    rgb = np.full((50, 3), 200, dtype=np.uint8)
    write_ply(tmp_path / "p.ply", xyz, rgb=rgb)
    pcd = o3d.io.read_point_cloud(str(tmp_path / "p.ply"))
    np.testing.assert_allclose(np.asarray(pcd.points), xyz, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(pcd.colors), 200 / 255, rtol=1e-6)


def test_ply_reads_ascii_and_mesh(tmp_path):
    text = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    (tmp_path / "m.ply").write_text(text)
    cloud = read_ply(tmp_path / "m.ply")
    assert cloud.xyz.shape == (3, 3) and cloud.faces.tolist() == [[0, 1, 2]]


def test_image_round_trip_is_rgb(tmp_path):
    img = np.zeros((4, 6, 3), dtype=np.uint8)
    img[..., 0] = 255  # pure red
    write_image(tmp_path / "i.png", img)
    back = read_image(tmp_path / "i.png")
    np.testing.assert_array_equal(back, img)
    import cv2

    assert cv2.imread(str(tmp_path / "i.png"))[0, 0].tolist() == [0, 0, 255]  # OpenCV sees BGR on disk


def test_mask_reads_bool(tmp_path):
    m = np.zeros((5, 7), dtype=np.uint8)
    m[1:3, 2:5] = 255
    write_image(tmp_path / "m.png", m)
    assert read_mask(tmp_path / "m.png").sum() == 6


def test_atomic_write_gets_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        write_pfm(tmp_path / "d.pfm", np.zeros((2, 2), dtype=np.float32))
    finally:
        os.umask(old)
    assert (tmp_path / "d.pfm").stat().st_mode & 0o777 == 0o644


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_open(target, "wb") as f:
        f.write(b"half")
        raise RuntimeError("crash")
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["out.bin"]


# --- malformed inputs: each must raise the project's error naming the file and the reason -----------

def _cam_lines() -> list[str]:
    return GOOD_CAM.format(depth="425.0 935.0").splitlines()


def _edit_cam(edit) -> str:
    lines = _cam_lines()
    edit(lines)
    return "\n".join(lines) + "\n"


MALFORMED_CAMS = {
    "truncated": ("\n".join(_cam_lines()[:6]) + "\n", "file ends early"),
    "non_numeric_K": (_edit_cam(lambda ls: ls.__setitem__(8, "0.0 abc 619.071")), "3 numbers for row 2 of the 3x3"),
    "short_extrinsic_row": (_edit_cam(lambda ls: ls.__setitem__(2, "-0.0147 0.9994 0.0282")), "expected 4 numbers"),
    "missing_header": (_edit_cam(lambda ls: ls.__setitem__(0, "extrinsics:")), "header 'extrinsic'"),
    "bad_last_row": (_edit_cam(lambda ls: ls.__setitem__(4, "0 0 1 1")), "'0 0 0 1'"),
    "not_a_rotation": (_edit_cam(lambda ls: ls.__setitem__(1, "2.0 0.0 0.0 1.0")), "not orthonormal"),
    "bad_K_last_row": (_edit_cam(lambda ls: ls.__setitem__(9, "0 0 2")), "last row of K"),
    "negative_focal": (_edit_cam(lambda ls: ls.__setitem__(7, "-2892.33 0.0 823.205")), "focal lengths"),
    "three_token_depth": (_edit_cam(lambda ls: ls.__setitem__(11, "425 2.5 192")), "got 3 numbers"),
    "nan_depth": (_edit_cam(lambda ls: ls.__setitem__(11, "nan 935")), "non-finite"),
    "trailing_garbage": (_edit_cam(lambda ls: ls.append("hello")), "unexpected content"),
    "max_below_min_4": (_edit_cam(lambda ls: ls.__setitem__(11, "425 2.5 192 300")), "not larger than DEPTH_MIN"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_CAMS))
def test_malformed_cam_raises_clear_error(tmp_path, case):
    text, reason = MALFORMED_CAMS[case]
    path = tmp_path / "00000003_cam.txt"
    path.write_text(text)
    with pytest.raises(MochaFormatError) as err:
        read_cam(path)
    message = str(err.value)
    assert str(path) in message and reason in message, message
    assert "\n" not in message


def test_wrong_depth_line_variant_is_refused(tmp_path):
    path = tmp_path / "00000000_cam.txt"
    path.write_text(GOOD_CAM.format(depth="425.0 2.5"))
    with pytest.raises(MochaFormatError, match=r"line 12: expected a depth line of variant min_max.*INTERVAL"):
        read_cam(path, expect_depth_line="min_max")


def test_missing_cam_is_input_error(tmp_path):
    with pytest.raises(MochaInputError, match="camera file not found"):
        read_cam(tmp_path / "nope_cam.txt")


MALFORMED_PAIRS = {
    "wrong_count": ("3\n0\n1 1 5.0\n1\n1 0 5.0\n", "the header says 3 views"),
    "id_out_of_range": ("2\n0\n1 7 5.0\n1\n1 0 5.0\n", "source view id 7 is out of range"),
    "self_pair": ("2\n0\n1 0 5.0\n1\n1 0 5.0\n", "lists itself"),
    "source_count_mismatch": ("2\n0\n2 1 5.0\n1\n1 0 5.0\n", "the line says 2 source views"),
    "non_integer_id": ("2\nzero\n1 1 5.0\n1\n1 0 5.0\n", "expected an integer reference view id"),
    "duplicate_ref": ("2\n0\n1 1 5.0\n0\n1 1 5.0\n", "appears twice"),
    "bad_score": ("2\n0\n1 1 high\n1\n1 0 5.0\n", "numeric scores"),
    "empty": ("", "empty file"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_PAIRS))
def test_malformed_pair_raises_clear_error(tmp_path, case):
    text, reason = MALFORMED_PAIRS[case]
    path = tmp_path / "pair.txt"
    path.write_text(text)
    with pytest.raises(MochaFormatError) as err:
        read_pair(path, num_views=2)
    assert str(path) in str(err.value) and reason in str(err.value), str(err.value)


def test_pair_with_dtu_header_bug_is_refused(tmp_path):
    # One public copy of the DTU pair.txt says "2" instead of "49" on its first line.
    lines = (DTU / "pair.txt").read_text().splitlines()
    (tmp_path / "pair.txt").write_text("\n".join(["2", *lines[1:]]) + "\n")
    with pytest.raises(MochaFormatError, match="the header says 2 views"):
        read_pair(tmp_path / "pair.txt")


MALFORMED_PFMS = {
    "bad_magic": (b"P7\n2 2\n-1.0\n" + b"\0" * 16, "expected 'PF' or 'Pf'"),
    "bad_size": (b"Pf\n2 x\n-1.0\n" + b"\0" * 16, "'<width> <height>'"),
    "zero_scale": (b"Pf\n2 2\n0\n" + b"\0" * 16, "non-zero"),
    "truncated_raster": (b"Pf\n2 2\n-1.0\n" + b"\0" * 12, "truncated"),
    "no_newline": (b"Pf", "on a line of its own"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_PFMS))
def test_malformed_pfm_raises_clear_error(tmp_path, case):
    data, reason = MALFORMED_PFMS[case]
    path = tmp_path / "depth.pfm"
    path.write_bytes(data)
    with pytest.raises(MochaFormatError) as err:
        read_pfm(path)
    assert str(path) in str(err.value) and reason in str(err.value), str(err.value)


def test_non_ply_and_broken_image_raise_clear_errors(tmp_path):
    (tmp_path / "x.ply").write_text("this is not a ply\n")
    with pytest.raises(MochaFormatError, match=r"x\.ply: not a readable PLY"):
        read_ply(tmp_path / "x.ply")
    (tmp_path / "x.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(MochaFormatError, match=r"x\.png: OpenCV cannot decode"):
        read_image(tmp_path / "x.png")
    (tmp_path / "n.ply").write_text("ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n")
    with pytest.raises(MochaFormatError, match="expected vertex properties x y z"):
        read_ply(tmp_path / "n.ply")


def _copy_scan(tmp_path: Path, cams: str = "quarter/cams") -> Path:
    scan = tmp_path / "scan24"
    (scan / "images").mkdir(parents=True)
    for v in range(3):
        shutil.copy(DTU / "quarter" / "images" / f"{v:08d}.png", scan / "images")
    shutil.copytree(DTU / cams, scan / "cams", ignore=lambda d, names: [n for n in names if int(n[:8]) >= 3])
    write_pair(scan / "pair.txt", ViewPairs(refs=[0, 1, 2], sources=[[1, 2], [0, 2], [1, 0]]))
    return scan


def test_scan_reads_valid_layout(tmp_path):
    scan = find_scan(_copy_scan(tmp_path))
    assert scan.view_ids == [0, 1, 2]
    assert scan.camera(1).K[0, 0] == pytest.approx(723.0, abs=2)


def test_scan_rejects_k_of_other_size(tmp_path):
    scan = _copy_scan(tmp_path, cams="cams_full")  # 1600x1200 K with 400x300 images
    with pytest.raises(MochaFormatError, match=r"00000000_cam\.txt: K has its principal point .* outside the 400x300"):
        find_scan(scan)


def test_scan_rejects_missing_image(tmp_path):
    scan = _copy_scan(tmp_path)
    os.remove(scan / "images" / "00000002.png")
    with pytest.raises(MochaInputError, match=r"views \[2\] have no image"):
        find_scan(scan)


# ---- COLMAP text model: the last image's POINTS2D line ---------------------------------------------------

_COLMAP_IMAGES = ("# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n"
                  "1 1 0 0 0 0 0 1 1 a.png\n"
                  "10.5 20.25 -1 30 40 7\n"
                  "2 0.7071067811865476 0 0.7071067811865476 0 0.5 0 2 1 b.png\n")


def _colmap_text_model(folder: Path, images: str) -> Path:
    folder.mkdir(parents=True)
    (folder / "cameras.txt").write_text("1 PINHOLE 64 48 50 50 32 24\n")
    (folder / "images.txt").write_text(images)
    (folder / "points3D.txt").write_text("7 0 0 5 255 255 255 0.5 1 1\n")
    return folder


def test_colmap_text_images_whose_last_image_has_no_points2d_line(tmp_path):
    from mocha_mvs.io.colmap import read_colmap_model

    # The file ends right after image 2's line; the explicit form has its empty POINTS2D line.
    cut = read_colmap_model(_colmap_text_model(tmp_path / "cut", _COLMAP_IMAGES))
    full = read_colmap_model(_colmap_text_model(tmp_path / "full", _COLMAP_IMAGES + "\n"))
    assert list(cut.images) == list(full.images) == [1, 2]
    for iid, im in full.images.items():
        got = cut.images[iid]
        assert (got.name, got.camera_id) == (im.name, im.camera_id)
        np.testing.assert_array_equal(got.cam_T_world, im.cam_T_world)
        np.testing.assert_array_equal(got.xys, im.xys)
        np.testing.assert_array_equal(got.point3d_ids, im.point3d_ids)
    assert cut.images[2].xys.shape == (0, 2) and cut.images[2].point3d_ids.size == 0
    np.testing.assert_array_equal(cut.images[1].xys, [[10.5, 20.25], [30, 40]])
    assert cut.images[1].point3d_ids.tolist() == [-1, 7]


def test_pycolmap_reads_the_same_file_without_error(tmp_path):
    # COLMAP's own reader is the reference for what the file may look like: it must not refuse it
    # either. (Its C++ reader keeps only the images whose POINTS2D line it found; ours keeps image 2
    # with no points, a superset with the same poses.)
    pycolmap = pytest.importorskip("pycolmap")
    from mocha_mvs.io.colmap import read_colmap_model

    folder = _colmap_text_model(tmp_path / "cut", _COLMAP_IMAGES)
    rec = pycolmap.Reconstruction(str(folder))
    ours = read_colmap_model(folder)
    assert 1 in rec.images and set(rec.images) <= set(ours.images)
    for iid, im in rec.images.items():
        np.testing.assert_allclose(im.cam_from_world().matrix(), ours.images[iid].cam_T_world[:3], atol=1e-12)
