import numpy as np
import pytest
from abot_edge.mapping import VoxelMap
from abot_edge.se3 import make_T, so3_exp
from abot_edge.writers import TrajectoryWriter, read_tum, write_ply, write_trajectory


def test_tum_and_kitti_round_trip(tmp_path, rng):
    poses = [make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for _ in range(10)]
    with TrajectoryWriter(tmp_path / "t.txt", tmp_path / "k.txt") as w:
        for i, T in enumerate(poses):
            w.write(T, 100.0 + i / 30)
    ts, got = read_tum(tmp_path / "t.txt")
    np.testing.assert_allclose(ts, 100.0 + np.arange(10) / 30, atol=1e-9)
    np.testing.assert_allclose(got, np.stack(poses), atol=1e-7)
    k = np.loadtxt(tmp_path / "k.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(k, np.stack(poses)[:, :3, :4], atol=1e-7)


def test_whole_trajectory_writes_the_same_files_as_the_streaming_writer(tmp_path, rng):
    poses = np.stack([make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3)) for _ in range(10)])
    t = 100.0 + np.arange(10) / 30
    with TrajectoryWriter(tmp_path / "t.txt", tmp_path / "k.txt") as w:
        for i in range(10):
            w.write(poses[i], t[i])
    write_trajectory(tmp_path / "t2.txt", tmp_path / "k2.txt", t, poses)
    assert (tmp_path / "t2.txt").read_text() == (tmp_path / "t.txt").read_text()
    assert (tmp_path / "k2.txt").read_text() == (tmp_path / "k.txt").read_text()
    assert not list(tmp_path.glob("*.tmp"))


def test_lines_are_on_disk_before_close(tmp_path):
    w = TrajectoryWriter(tmp_path / "t.txt")
    w.write(np.eye(4), 1.0)
    assert len((tmp_path / "t.txt").read_text().splitlines()) == 2  # header + flushed line
    w.close()


def test_ply_binary_header_and_payload(tmp_path, rng):
    pts = rng.normal(size=(100, 3)).astype(np.float32)
    cols = rng.random((100, 3)).astype(np.float32)
    p = write_ply(tmp_path / "m.ply", pts, cols)
    raw = p.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    assert b"element vertex 100" in head and b"property uchar red" in head
    rec = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], 1), pts)


def test_voxel_map_is_bounded_by_volume_not_frames(rng):
    vm = VoxelMap(voxel_size=0.1, conf_threshold=0.5)
    for _ in range(50):  # the same 1 m^3 seen 50 times
        pts = rng.random((2000, 3)).astype(np.float32)
        vm.insert(pts, np.ones(2000))
    assert len(vm) <= 1000
    first = len(vm)
    vm.insert(rng.random((2000, 3)).astype(np.float32), np.ones(2000))
    assert len(vm) <= 1000 and len(vm) >= first
    n = vm.insert(rng.random((100, 3)).astype(np.float32) + 5, np.zeros(100))  # low confidence: dropped
    assert n == 0
    assert vm.confident_fraction() == pytest.approx(51 * 2000 / (51 * 2000 + 100))
    pts, _ = vm.points()
    assert pts.min() >= 0 and pts.max() <= 1
    assert VoxelMap().confident_fraction() is None


def test_voxel_map_means_equal_a_per_voxel_reference(rng):
    """Each voxel's point and colour are the means of every confident point
    that fell in it, over all frames (a dict-of-lists reference)."""
    vm = VoxelMap(voxel_size=0.25, conf_threshold=0.3, max_points_per_frame=10**6)
    ref: dict = {}
    for f in range(6):
        pts = (rng.normal(size=(500, 3)) + [0.3 * f, 0, 0]).astype(np.float32)
        col = rng.random((500, 3)).astype(np.float32)
        conf = rng.random(500).astype(np.float32)
        vm.insert(pts, conf, col)
        for p, c, k in zip(pts, col, conf, strict=True):
            if k >= 0.3:
                ref.setdefault(tuple(np.floor(p / 0.25).astype(int)), []).append(np.r_[p, c])
    pts, cols = vm.points()
    assert len(vm) == len(ref)
    got = {tuple(np.floor(p / 0.25).astype(int)): np.r_[p, c] for p, c in zip(pts, cols, strict=True)}
    for key, rows in ref.items():
        np.testing.assert_allclose(got[key], np.mean(rows, 0), atol=1e-5)


def test_map_inserter_builds_the_same_map_on_its_thread(rng):
    """Frames handed to the map's thread give the map that inserting them in
    order gives; close() waits for the last ones; a failed insert is raised
    to the caller, not lost."""
    from abot_edge.mapping import MapInserter

    frames = [
        ((rng.normal(size=(3000, 3)) + [0.2 * f, 0, 0]).astype(np.float32), rng.random(3000), rng.random((3000, 3)))
        for f in range(20)
    ]
    ref = VoxelMap(voxel_size=0.1, conf_threshold=0.2, max_points_per_frame=10**6)
    for p, c, col in frames:
        ref.insert(p, c, col)
    vm = VoxelMap(voxel_size=0.1, conf_threshold=0.2, max_points_per_frame=10**6)
    ins = MapInserter(vm, depth=2)
    for p, c, col in frames:
        ins.put(p, c, col)
    ins.close()
    assert np.array_equal(vm.keys, ref.keys) and np.array_equal(vm.counts, ref.counts)
    np.testing.assert_allclose(vm.points()[0], ref.points()[0])
    with pytest.raises(RuntimeError, match="after close"):
        ins.put(*frames[0])
    bad = MapInserter(VoxelMap())
    bad.put(np.zeros((5, 3), np.float32), np.ones(4))  # conf of the wrong length
    with pytest.raises((ValueError, IndexError)):
        bad.close()
