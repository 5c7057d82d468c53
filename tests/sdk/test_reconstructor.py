import numpy as np
import pytest
from abot_edge import InputError, KVRing, ProviderError, StreamingReconstructor
from abot_edge.runtime import RuntimeConfig, resolve_providers
from abot_edge.se3 import so3_exp


@pytest.fixture
def rec(tiny_package):
    with StreamingReconstructor(tiny_package) as r:
        yield r


def test_first_frame_identity_then_poses(rec, frames):
    r0 = rec.step(frames[0], timestamp=0.0)
    assert r0.index == 0 and r0.T_prev_cur is None and r0.dw is None
    np.testing.assert_array_equal(r0.T_world_cam, np.eye(4))
    assert r0.points_cam.shape == (112, 196, 3) and r0.conf.shape == (112, 196)
    assert ((r0.conf > 0) & (r0.conf < 1)).all()
    r1 = rec.step(frames[1], timestamp=0.1)
    assert r1.T_prev_cur.shape == (4, 4) and r1.dw.shape == (3,)
    np.testing.assert_allclose(r1.T_world_cam, r1.T_prev_cur, atol=1e-12)
    R = r1.T_world_cam[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(
        r1.points_world, r1.points_cam @ R.T.astype(np.float32) + r1.T_world_cam[:3, 3].astype(np.float32), atol=1e-4
    )


def test_ring_cache_is_fixed_and_holds_k_minus_1(rec, frames):
    K = rec.K
    buf_ptr = rec.ring.buf.ctypes.data
    for i in range(3 * K):
        rec.step(frames[i % len(frames)])
        # K slots: the K-1 frames the next step attends to, plus the one it evicts
        assert rec.ring.n_valid() == min(i + 1, K)
        assert rec.ring.slot == (i + 1) % K
    assert rec.ring.buf.ctypes.data == buf_ptr  # never reallocated
    assert np.isfinite(rec.ring.buf).all()


def test_reset_reproduces_the_stream(rec, frames):
    a = [rec.step(f).T_world_cam for f in frames[:15]]
    rec.reset()
    b = [rec.step(f).T_world_cam for f in frames[:15]]
    np.testing.assert_array_equal(np.stack(a), np.stack(b))


def test_pose_only_matches_full_poses(tiny_package, frames):
    with StreamingReconstructor(tiny_package) as full, StreamingReconstructor(tiny_package, pose_only=True) as po:
        for f in frames[:14]:
            a, b = full.step(f), po.step(f)
            np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
            assert b.points_cam is None and b.conf is None


def test_refiner_off_descriptor_and_dense_override(tiny_package, frames):
    with (
        StreamingReconstructor(tiny_package, descriptors=True) as on,
        StreamingReconstructor(tiny_package, refiner=False, dense_every=100) as off,
    ):
        for k, f in enumerate(frames[:6]):
            a, b = on.step(f), off.step(f, dense=k == 4)
            assert a.descriptor.shape == (on._tokens[0].shape[-1],) and np.isfinite(a.descriptor).all()
            assert b.descriptor is None and b.dw is None and (b.points_cam is not None) == (k == 4)  # the override wins
            if k:
                # same decoder output; the refiner's residual is the whole difference
                R_off = b.T_prev_cur[:3, :3]
                np.testing.assert_allclose(a.T_prev_cur[:3, :3], R_off @ so3_exp(a.dw), atol=1e-6)
            else:
                assert a.dw is None
        assert "refiner" in on.graph_latency_ms() and "refiner" not in off.graph_latency_ms()


def test_dense_every(tiny_package, frames):
    with StreamingReconstructor(tiny_package, dense_every=3) as r:
        got = [r.step(f).points_cam is not None for f in frames[:7]]
    assert got == [True, False, False, True, False, False, True]


@pytest.mark.parametrize(
    "bad, match",
    [
        (None, "None"),
        (np.zeros((0, 0, 3), np.uint8), "empty"),
        (np.zeros((20, 30, 5), np.uint8), "shape"),
        (np.zeros((20, 30, 3), np.int32), "dtype"),
        (np.full((20, 30, 3), np.nan, np.float32), "NaN"),
        (np.full((20, 30, 3), 7.0, np.float32), r"\[0, 1\]"),
    ],
)
def test_bad_frames_raise_and_leave_stream_intact(rec, frames, bad, match):
    rec.step(frames[0])
    before = rec.ring.buf.copy(), rec.index
    with pytest.raises(InputError, match=match):
        rec.step(bad)
    np.testing.assert_array_equal(rec.ring.buf, before[0])
    assert rec.index == before[1] and rec.stats["skipped"] == 1
    rec.step(frames[1])  # the stream goes on


def test_timestamps_backwards_are_dropped(rec, frames):
    rec.step(frames[0], timestamp=1.0)
    with pytest.raises(InputError, match="not after the previous"):
        rec.step(frames[1], timestamp=0.5)
    with pytest.raises(InputError, match="not finite"):
        rec.step(frames[1], timestamp=float("nan"))
    assert rec.step(frames[1], timestamp=1.1).index == 1


def test_odd_sizes_gray_bgr_and_size_change_mid_stream(tiny_package, frames):
    with StreamingReconstructor(tiny_package, color="bgr") as r:
        r.step(frames[0][..., ::-1])
        x_bgr = r._images[0].copy()
    with StreamingReconstructor(tiny_package) as r:
        r.step(frames[0])
        np.testing.assert_allclose(r._images[0], x_bgr, atol=1e-6)
        r.step(frames[1][:97, :131])  # odd size: resize + pad
        r.step(frames[2][..., 0])  # grayscale HxW
        r.step(np.ascontiguousarray(frames[3][:, :, :1]))  # HxWx1
        r.step(frames[4].astype(np.float32) / 255)  # float in [0, 1]
        assert r.stats["size_changes"] == 2 and r.stats["frames"] == 5


def test_paper_style_fit_crop_and_pad(rec):
    tall = np.zeros((400, 196, 3), np.uint8)
    tall[:100] = 255  # cropped away by the centre crop
    assert rec.prepare(tall).max() == 0.0
    wide = np.full((50, 392, 3), 100, np.uint8)  # 25 px high at width 196 -> padded with its mean
    out = rec.prepare(wide)
    assert out.shape == (112, 196, 3) and np.allclose(out, 100 / 255, atol=1e-4)


def test_missing_provider_says_what_to_install(tiny_package):
    with pytest.raises(ProviderError, match="onnxruntime-gpu|lacks"):
        resolve_providers(RuntimeConfig(provider="cuda"))
    with pytest.raises(ProviderError, match="unknown provider"):
        resolve_providers(RuntimeConfig(provider="tpu"))
    assert resolve_providers(RuntimeConfig(provider="migraphx", fallback_to_cpu=True)) == ["CPUExecutionProvider"]
    with StreamingReconstructor(tiny_package, provider="cuda", fallback_to_cpu=True) as r:
        assert r.step(np.zeros((50, 50, 3), np.uint8)).index == 0


def test_kvring_slot_rotation():
    ring = KVRing([4, 1, 2, 1, 3, 2])
    seen = []
    for n in range(9):
        s = ring.begin()
        assert ring.valid[s] == 0
        seen.append(s)
        ring.commit()
        assert ring.n_valid() == min(n + 1, 4)
    # begin() is what evicts: after it, at most K-1 slots are visible to the graph
    ring.begin()
    assert ring.n_valid() == 3
    assert seen == [0, 1, 2, 3, 0, 1, 2, 3, 0]


def test_device_buffer_path_equals_host_path(tiny_package, frames):
    """The OrtValue/address path the GPU uses (ring slots bound by pointer),
    exercised on CPU: bit-identical to the numpy path over 2K frames."""
    with (
        StreamingReconstructor(tiny_package) as host,
        StreamingReconstructor(tiny_package, device_buffers="cpu") as dev,
    ):
        ptr = dev.ring.buf.ptr
        for i in range(2 * host.K):
            a, b = host.step(frames[i % len(frames)]), dev.step(frames[i % len(frames)])
            np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
            np.testing.assert_array_equal(a.points_cam, b.points_cam)
        np.testing.assert_array_equal(host.ring.buf, dev.ring.buf.numpy())
        assert dev.ring.buf.ptr == ptr
        dev.reset()
        assert not dev.ring.buf.numpy().any()


def _step_all(rec, items):
    """What step() gives on a feed of (image, timestamp) items, skipping bad ones as run does."""
    out = []
    for k, (img, ts) in enumerate(items):
        try:
            out.append((k, rec.step(img, timestamp=ts)))
        except InputError:
            pass
    return out


def _same(a, b):
    assert [t for t, _ in a] == [t for t, _ in b]
    for (_, x), (_, y) in zip(a, b, strict=True):
        assert x.index == y.index and x.timestamp == y.timestamp
        np.testing.assert_array_equal(x.T_world_cam, y.T_world_cam)
        for k in ("points_cam", "conf", "descriptor", "dw"):
            u, v = getattr(x, k), getattr(y, k)
            assert (u is None) == (v is None), k
            if u is not None:
                np.testing.assert_array_equal(u, v)


def test_stream_gives_the_results_of_step_in_order_and_skips_bad_frames(tiny_package, frames):
    """The lookahead feed (the next frame encoded beside this one's decoder
    step, the dense head beside the next decoder step) returns exactly what
    step() does, frame for frame: poses, points on the dense_every schedule,
    descriptors; a frame with a backwards timestamp and an unreadable one are
    skipped and counted; the stream goes on with step() after it."""
    items = [(frames[k], 0.1 * k) for k in range(9)]
    items[3] = (frames[3], 0.05)  # before frame 2's timestamp
    items[6] = (np.zeros((4,), np.uint8), 0.6)  # not an image
    opts = dict(descriptors=True, dense_every=2)
    with (
        StreamingReconstructor(tiny_package, **opts) as a,
        StreamingReconstructor(tiny_package, threads=1, **opts) as b,
    ):
        want = _step_all(a, items)
        got = list(b.stream(items))
        _same(want, got)
        assert [t for t, _ in got] == [0, 1, 2, 4, 5, 7, 8]
        assert b.stats["skipped"] == a.stats["skipped"] == 2 and b.index == a.index == 7
        assert sum(r.points_cam is not None for _, r in got) == 4  # frames 0, 2, 4, 6 of the stream
        # the state after the feed is the state after the same steps
        _same([(0, a.step(frames[9], timestamp=1.0))], [(0, b.step(frames[9], timestamp=1.0))])
        # tags and Frames: each item can say what it is
        from abot_edge.source import Frame

        feed = [Frame(frames[10], 2_000_000_000, 42), (frames[11], 2.1, "x")]
        assert [t for t, _ in b.stream(feed)] == [42, "x"]
        assert [t for t, _ in b.stream(((frames[k], 3 + 0.1 * k) for k in range(9)), limit=3)] == [0, 1, 2]
        assert b.index == 13  # 8 before the two fed Frames, then 3
        with pytest.raises(InputError, match="not 4 values"):
            list(b.stream([(frames[12], 2.2, 1, 2)]))


def test_stream_hands_over_what_is_done_on_a_feed_error_or_an_early_stop(tiny_package, frames):
    """A feed that dies: every frame before it comes out, then its error; a
    consumer that stops early: the frame read ahead is dropped and the stream
    is that of the frames processed (step() goes on as after them)."""
    from abot_edge import SourceError

    def dying():
        for k in range(4):
            yield frames[k], 0.1 * k
        raise SourceError("camera unplugged")

    with StreamingReconstructor(tiny_package, threads=1) as rec:
        got = []
        with pytest.raises(SourceError, match="unplugged"):
            for tag, _ in rec.stream(dying()):
                got.append(tag)
        assert got == [0, 1, 2, 3] and rec.index == 4
        with pytest.raises(InputError, match="while stream"):
            gen = rec.stream((frames[k], 1 + 0.1 * k) for k in range(8))
            next(gen)
            rec.step(frames[0])
        gen.close()
        rec.reset()
        for tag, _ in rec.stream((frames[k], 0.1 * k) for k in range(10)):
            if tag == 1:
                break  # frame 2 is processed (its result not yet out), frame 3 was read ahead
        assert rec.index == 3
        with StreamingReconstructor(tiny_package) as seq:
            want = _step_all(seq, [(frames[0], 0.0), (frames[1], 0.1), (frames[2], 0.2), (frames[5], 0.25)])
        _same(want[-1:], [(3, rec.step(frames[5], timestamp=0.25))])  # 0.25: after frame 2, not frame 3
