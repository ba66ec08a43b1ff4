"""Issue 16: the numba fusion kernels against the numpy reference, their depth pool, backends, the PLY writer.

The whole-scan equivalence (identical masks, points to 2e-4 mm, every mode) is in tests/test_fusion.py,
parametrised over both backends; here the kernels' pieces are held to ``reference.py`` one by one.
"""

from __future__ import annotations

import numpy as np
import plyfile
import pytest
import torch

from mocha_mvs.errors import MochaInputError
from mocha_mvs.fusion import cpu_path, reference
from mocha_mvs.fusion.config import FusionConfig
from mocha_mvs.fusion.fuse import fuse_scan, resolve_backend
from mocha_mvs.fusion.inputs import open_inputs
from mocha_mvs.io.ply import point_buffer, read_ply, write_ply, write_points

needs_numba = pytest.mark.skipif(not cpu_path.numba_available(), reason="numba is not installed")


def _look_at(centre, target):
    """4 x 4 cam_T_world of a camera at ``centre`` looking at ``target`` (y down)."""
    z = target - centre
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ centre
    return T


def _plane_depth(K, cam_T_world, h, w):
    """H x W depth of the world plane z = 0 seen by the camera."""
    R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
    centre = -R.T @ t
    x, y = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([x, y, np.ones_like(x)], -1) @ np.linalg.inv(K).T @ R  # world directions, camera z = 1
    return -centre[2] / rays[..., 2]


def _row_round_trip(depth_ref, depth_src, fwd, back):
    """The kernels' three row passes over every row: (defined, dist, rel, z') as H x W arrays."""
    from mocha_mvs.fusion import kernels

    h, w = depth_ref.shape
    padded = np.zeros((h + 2, w + 2), dtype=np.float32)
    padded[1:-1, 1:-1] = depth_src
    out = [np.empty((h, w), dtype=bool), np.empty((h, w)), np.empty((h, w)), np.empty((h, w))]
    u, v, xs = np.empty(w), np.empty(w), np.arange(w, dtype=np.float64)
    corner, sampled = np.empty(w, dtype=np.int32), np.empty(w, dtype=bool)
    taps = np.empty((4, w), dtype=np.float32)
    for y in range(h):
        row = depth_ref[y].astype(np.float32)
        kernels._project_row(row, y, xs, fwd, 0, w, h, w + 2, u, v, corner, sampled)
        kernels._gather_row(padded.reshape(-1), w + 2, corner, w, taps)
        dist, rel, z2, ok = out[1][y], out[2][y], out[3][y], out[0][y]
        kernels._errors_row(row, y, xs, back, 0, u, v, sampled, taps, w, dist, rel, z2, ok)
    return out


@needs_numba
@pytest.mark.parametrize("case", ["facing", "sideways", "behind"])
def test_row_round_trip_equals_the_reference_pixel_by_pixel(case):
    rng = np.random.default_rng(7)
    h, w = 24, 32
    K = np.array([[30.0, 0.0, 15.3], [0.0, 31.0, 11.8], [0.0, 0.0, 1.0]])
    ref_T = _look_at(np.array([0.0, 0.0, -10.0]), np.zeros(3))
    src_centre = {"facing": [1.5, 0.2, -10.0], "sideways": [9.0, 0.0, -4.0], "behind": [0.0, 0.0, 8.0]}[case]
    src_T = _look_at(np.array(src_centre), np.zeros(3) if case != "behind" else np.array([0.0, 0.0, 20.0]))
    depth_ref = rng.uniform(8.0, 12.0, (h, w)).astype(np.float32)
    depth_ref[rng.random((h, w)) < 0.05] = 0.0  # invalid reference pixels
    depth_src = rng.uniform(8.0, 12.0, (h, w)).astype(np.float32)
    depth_src[rng.random((h, w)) < 0.1] = 0.0  # invalid source pixels
    ref = reference.RefView(depth_ref.astype(np.float64), None, K, ref_T, None)
    src = reference.RefView(depth_src.astype(np.float64), None, K, src_T, None)
    dist, rel, z2 = reference.pair_errors(ref, src)
    fwd, back = cpu_path.pixel_matrices(K, ref_T, K[None], src_T[None])
    ok, d_k, r_k, z_k = _row_round_trip(depth_ref, depth_src, fwd, back)
    np.testing.assert_array_equal(ok, np.isfinite(dist))
    np.testing.assert_allclose(d_k[ok], dist[ok], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(r_k[ok], rel[ok], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(z_k[ok], z2[ok], rtol=1e-12)
    # The cases reach what they are named for: most pixels defined facing, some sideways, none behind.
    defined = int(ok.sum())
    assert {"facing": defined > 0.5 * h * w, "sideways": 0 < defined < 0.9 * h * w, "behind": defined == 0}[case]


@needs_numba
def test_bilinear_samples_equal_the_reference_at_borders_and_outside():
    from mocha_mvs.fusion import kernels

    rng = np.random.default_rng(3)
    h, w = 5, 7
    image = rng.uniform(1, 2, (h, w)).astype(np.float32)
    padded = np.zeros((h + 2, w + 2), dtype=np.float32)
    padded[1:-1, 1:-1] = image
    points = np.concatenate([rng.uniform(-0.999, 6.999, (400, 2)) * [1, (h - 0.001) / w],
                             [[-0.999, -0.5], [6.999, 4.999], [0.0, 0.0], [6.0, 4.0], [-0.5, 4.5]]])
    u, v = points[:, 0].copy(), points[:, 1].copy()
    n = len(u)
    corner = ((np.floor(v) + 1) * (w + 2) + np.floor(u) + 1).astype(np.int32)
    taps = np.empty((4, n), dtype=np.float32)
    kernels._gather_row(padded.reshape(-1), w + 2, corner, n, taps)
    ds = [kernels._bilinear(a, b, 1.0, *t.astype(np.float64)) for a, b, t in zip(u, v, taps.T, strict=True)]
    expect = [reference.bilinear_zero(image.astype(np.float64), a, b) for a, b in points]
    np.testing.assert_allclose(ds, expect, rtol=0, atol=1e-12)


@needs_numba
@pytest.mark.parametrize("width", [32, 850])  # 850: rows of real views' length
@pytest.mark.parametrize("copies", [1, 3, 256])  # 256 = 0 mod 128: unclipped 7-bit fields would read 0
def test_check_kernel_follows_the_literal_rules(copies, width):
    """check_reference against the rules written out over the row passes' errors, with ``copies``
    identical sources. Dynamic (per-level counts in 7-bit fields of one uint64, clipped every 64
    sources): level i counts ``copies`` where the score e < i, so a pixel passes iff some level
    i <= copies has e < i. Normal: it passes iff copies >= min_views and dist, rel are under the
    thresholds. Either way its depth is (d + copies z') / (1 + copies) over the consistent sources."""
    from mocha_mvs.fusion import kernels
    from mocha_mvs.fusion.config import DYNAMIC_LEVELS

    rng = np.random.default_rng(11)
    h, w = 24, width
    K = np.array([[0.94 * w, 0.0, w / 2 - 0.7], [0.0, 31.0, 11.8], [0.0, 0.0, 1.0]])
    ref_T = _look_at(np.array([0.0, 0.0, -10.0]), np.zeros(3))
    src_T = _look_at(np.array([1.5, 0.2, -10.0]), np.zeros(3))
    # The plane z = 0 seen by both cameras, with noise that spreads the scores over all the levels.
    depth_ref = (_plane_depth(K, ref_T, h, w) * rng.uniform(0.995, 1.005, (h, w))).astype(np.float32)
    depth_src = (_plane_depth(K, src_T, h, w) * rng.uniform(0.96, 1.04, (h, w))).astype(np.float32)
    fwd, back = cpu_path.pixel_matrices(K, ref_T, K[None], src_T[None])
    ok, dist, rel, z2 = _row_round_trip(depth_ref, depth_src, fwd, back)
    pool = np.zeros((2, h + 2, w + 2), dtype=np.float32)
    pool[0, 1:-1, 1:-1], pool[1, 1:-1, 1:-1] = depth_ref, depth_src
    lo, hi = DYNAMIC_LEVELS[0], DYNAMIC_LEVELS[-1]
    scale_px, scale_rel, pixel, rel_thresh, min_views = 1.5, 300.0, 1.0, 0.01, 2
    e = np.where(ok, np.maximum(dist * scale_px, rel * scale_rel), np.inf)
    dynamic = np.zeros((h, w), dtype=bool)
    for i in DYNAMIC_LEVELS:
        dynamic |= (copies >= i) & (e < i)
    consistent = {kernels.MODE_DYNAMIC: e < hi, kernels.MODE_NORMAL: ok & (dist < pixel) & (rel < rel_thresh)}
    normal = consistent[kernels.MODE_NORMAL] & (copies >= min_views)
    expect = {kernels.MODE_DYNAMIC: dynamic, kernels.MODE_NORMAL: normal}
    for mode in (kernels.MODE_DYNAMIC, kernels.MODE_NORMAL):
        out_pass, out_value, row_counts = np.empty((h, w), np.uint8), np.empty((h, w)), np.empty(h, np.int64)
        work = kernels.workspace(h, w, copies, False)
        kernels.check_reference(pool, 0, out_pass.view(bool), False, np.ones(copies, np.int64),
                                np.repeat(fwd, copies, 0), np.repeat(back, copies, 0), mode=mode, pixel=pixel,
                                rel=rel_thresh, min_views=min_views, scale_px=scale_px, scale_rel=scale_rel,
                                level_lo=lo, level_hi=hi, out_pass=out_pass, out_value=out_value,
                                row_counts=row_counts, work=work, threads=2)
        passed = out_pass.view(bool)
        np.testing.assert_array_equal(passed, expect[mode])
        # The case sorts pixels both ways along the whole row.
        assert copies == 1 or all(0 < expect[mode][:, x0:x0 + 400].sum() < h * min(400, w - x0)
                                  for x0 in range(0, w, 400))
        c = consistent[mode]
        depth = (depth_ref + copies * np.where(c, z2, 0.0)) / (1 + copies * c)
        np.testing.assert_allclose(out_value[passed], depth[passed], rtol=1e-12)
        np.testing.assert_array_equal(row_counts, expect[mode].sum(1))


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory):
    from test_fusion import _make_scan

    root = tmp_path_factory.mktemp("kernels")
    scan, depths, *_ = _make_scan(root, views=[0, 1, 9, 10, 11, 2, 8], scale=0.1)
    return scan, depths


@needs_numba
@pytest.mark.parametrize("mode", ["normal", "dynamic", "igev"])
def test_a_small_pool_reads_maps_again_and_gives_the_same_cloud(small_scan, mode, monkeypatch):
    scan, depths = small_scan
    # Two sources per view, so that two references with their sources (the pool's floor) are fewer
    # than the scan's 7 views.
    config = FusionConfig(mode=mode, num_src=2, min_views=2)
    full = fuse_scan(open_inputs(scan, depths, num_src=2), config, backend="numba", keep_pixels=True)
    inputs = open_inputs(scan, depths, num_src=2)
    one_map = 4 * inputs.size[0] * inputs.size[1]
    reads = []
    read = inputs.read_depth_into
    monkeypatch.setattr(inputs, "read_depth_into", lambda v, out: reads.append(v) or read(v, out))
    inputs.cache_bytes = one_map  # below the pool's floor: two references with their sources
    capacity = cpu_path.pool_capacity(inputs)
    assert capacity == 2 * max(1 + len(s) for _, s in inputs.pairs) < len(inputs.views)
    small = fuse_scan(inputs, config, backend="numba", keep_pixels=True)
    np.testing.assert_array_equal(small.pixel, full.pixel)
    np.testing.assert_array_equal(small.xyz, full.xyz)
    assert small.stats == full.stats and small.t == full.t
    assert len(reads) > len(inputs.views)  # maps were evicted and read again

    inputs = open_inputs(scan, depths, num_src=2)
    reads.clear()
    monkeypatch.setattr(inputs, "read_depth_into", lambda v, out: reads.append(v) or read(v, out))
    fuse_scan(inputs, config, backend="numba")
    # The default pool holds the scan: one read per map, igev's two passes included.
    assert sorted(reads) == sorted(inputs.views)


@needs_numba
@pytest.mark.parametrize("mode", ["normal", "dynamic", "igev"])
def test_numba_and_torch_float64_give_the_same_points(small_scan, mode):
    scan, depths = small_scan
    config = FusionConfig(mode=mode)
    a = fuse_scan(open_inputs(scan, depths), config, backend="numba", dtype=torch.float64, keep_pixels=True)
    b = fuse_scan(open_inputs(scan, depths), config, backend="torch", dtype=torch.float64, keep_pixels=True)
    np.testing.assert_array_equal(a.pixel, b.pixel)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_allclose(a.xyz, b.xyz, rtol=0, atol=2e-4)
    assert a.stats == b.stats and a.t == b.t


def test_backend_resolution(monkeypatch):
    cpu = torch.device("cpu")
    assert resolve_backend("torch", cpu) == "torch"
    assert resolve_backend("auto", torch.device("cuda", 0)) == "torch"  # the kernels are CPU code
    with pytest.raises(MochaInputError, match="CPU only"):
        resolve_backend("numba", torch.device("cuda", 0))
    with pytest.raises(MochaInputError, match="expected one of"):
        resolve_backend("fast", cpu)
    monkeypatch.setattr(cpu_path, "numba_available", lambda: False)
    assert resolve_backend("auto", cpu) == "torch"
    with pytest.raises(MochaInputError, match=r"pip install -e '.\[fast\]'"):
        resolve_backend("numba", cpu)


def test_cli_backend_numba_without_numba_is_refused_in_one_line(small_scan, tmp_path, capsys, monkeypatch):
    from mocha_mvs.cli import main

    scan, depths = small_scan
    monkeypatch.setattr(cpu_path, "numba_available", lambda: False)
    rc = main(["fuse", "--scan-dir", str(scan), "--depth-dir", str(depths), "--out", str(tmp_path / "a.ply"),
               "--backend", "numba"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "numba is not installed" in err[0]
    assert not (tmp_path / "a.ply").exists()


# ---- the PLY writer -------------------------------------------------------------------------------------

def _plyfile_bytes(path, fields, columns):
    vertex = np.empty(len(columns[0]), dtype=fields)
    for (name, _), col in zip(fields, columns, strict=True):
        vertex[name] = col
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=False, byte_order="<").write(str(path))
    return path.read_bytes()


@pytest.mark.parametrize("attrs", [(), ("rgb",), ("normals", "rgb", "confidence"), ("confidence",)])
def test_written_ply_has_the_bytes_of_plyfile(tmp_path, attrs):
    rng = np.random.default_rng(0)
    n = 1000
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (n, 3)).astype(np.uint8)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    conf = rng.random(n).astype(np.float32)
    fields, columns = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")], list(xyz.T)
    if "normals" in attrs:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
        columns += list(normals.T)
    if "rgb" in attrs:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        columns += list(rgb.T)
    if "confidence" in attrs:
        fields += [("confidence", "<f4")]
        columns += [conf]
    expect = _plyfile_bytes(tmp_path / "plyfile.ply", fields, columns)
    write_ply(tmp_path / "ours.ply", xyz, rgb=rgb if "rgb" in attrs else None,
              normals=normals if "normals" in attrs else None, confidence=conf if "confidence" in attrs else None)
    mine = (tmp_path / "ours.ply").read_bytes()
    head_a, body_a = expect.split(b"end_header\n", 1)
    head_b, body_b = mine.split(b"end_header\n", 1)
    assert body_b == body_a
    # Same elements and properties, whatever plyfile adds as comments or spacing.
    lines = [ln for ln in head_a.split(b"\n") if ln and not ln.startswith(b"comment")]
    assert [ln for ln in head_b.split(b"\n") if ln] == lines
    back = read_ply(tmp_path / "ours.ply")
    np.testing.assert_array_equal(back.xyz, xyz)


def test_point_buffer_records_are_written_as_they_are(tmp_path):
    buffer = point_buffer(10)
    buffer["xyz"] = np.arange(30, dtype=np.float32).reshape(10, 3)
    buffer["rgb"] = np.arange(30, dtype=np.uint8).reshape(10, 3)
    assert buffer.itemsize == 15 and buffer["xyz"].shape == (10, 3)
    write_points(tmp_path / "p.ply", buffer[:7])
    body = (tmp_path / "p.ply").read_bytes().split(b"end_header\n", 1)[1]
    assert body == buffer[:7].tobytes()
    cloud = read_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(cloud.xyz, buffer["xyz"][:7])
    np.testing.assert_array_equal(cloud.rgb, buffer["rgb"][:7])


def test_fused_result_is_its_own_ply_records(small_scan, tmp_path):
    from mocha_mvs.fusion.fuse import write_cloud

    scan, depths = small_scan
    result = fuse_scan(open_inputs(scan, depths), FusionConfig(mode="dynamic"))
    assert result.vertex is not None and np.shares_memory(result.xyz, result.vertex)
    write_cloud(tmp_path / "c.ply", result)
    cloud = read_ply(tmp_path / "c.ply")
    np.testing.assert_array_equal(cloud.xyz, result.xyz)
    np.testing.assert_array_equal(cloud.rgb, result.rgb)


# ---- streaming the cloud to its PLY --------------------------------------------------------------------

@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_streamed_ply_holds_the_points_fused_in_memory(small_scan, tmp_path, backend):
    if backend == "numba" and not cpu_path.numba_available():
        pytest.skip("numba is not installed")
    scan, depths = small_scan
    config = FusionConfig(mode="dynamic")
    in_memory = fuse_scan(open_inputs(scan, depths), config, backend=backend)
    streamed = fuse_scan(open_inputs(scan, depths), config, backend=backend, out=tmp_path / "s.ply")
    assert streamed.xyz is None and streamed.path == str(tmp_path / "s.ply") and streamed.finish_seconds >= 0
    assert len(streamed) == len(in_memory) and streamed.stats == in_memory.stats
    body = (tmp_path / "s.ply").read_bytes().split(b"end_header\n", 1)[1]
    assert body == in_memory.vertex.tobytes()
    cloud = read_ply(tmp_path / "s.ply")
    np.testing.assert_array_equal(cloud.xyz, in_memory.xyz)
    np.testing.assert_array_equal(cloud.rgb, in_memory.rgb)
    assert [p.name for p in tmp_path.iterdir()] == ["s.ply"]  # no temporary left beside it


def test_streamed_header_is_rewritten_in_place_and_read_by_plyfile_and_open3d(tmp_path):
    import open3d as o3d

    from mocha_mvs.io.ply import PointStream

    records = point_buffer(12345)
    records["xyz"] = np.random.default_rng(0).random((12345, 3), dtype=np.float32)
    records["rgb"] = 9
    with PointStream(tmp_path / "p.ply", records.dtype, sync_bytes=50_000) as stream:
        for chunk in np.array_split(records, 7):
            stream.write(chunk)
    data = (tmp_path / "p.ply").read_bytes()
    head, body = data.split(b"end_header\n", 1)
    assert b"element vertex 12345\n" in head and body == records.tobytes()
    assert len(plyfile.PlyData.read(str(tmp_path / "p.ply"))["vertex"].data) == 12345
    np.testing.assert_array_equal(np.asarray(o3d.io.read_point_cloud(str(tmp_path / "p.ply")).points),
                                  records["xyz"].astype(np.float64))


def test_a_failed_stream_leaves_no_file(tmp_path, small_scan, monkeypatch):
    from mocha_mvs.io.ply import PointStream

    records = point_buffer(10)
    records["xyz"], records["rgb"] = 1.0, 2

    def disk_full(self, chunk):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(PointStream, "_append", disk_full)
    with pytest.raises(OSError, match="No space"), PointStream(tmp_path / "p.ply", records.dtype) as stream:
        stream.write(records)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    # Fusion that fails (no point survives anywhere) streams nothing under the name either.
    scan, depths = small_scan
    with pytest.raises(MochaInputError, match="no point survived"):
        fuse_scan(open_inputs(scan, depths), FusionConfig(mode="normal", min_views=99), out=tmp_path / "f.ply")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="keep_pixels"):
        fuse_scan(open_inputs(scan, depths), FusionConfig(), keep_pixels=True, out=tmp_path / "g.ply")
