"""StreamingReconstructor: the per-frame API a robot runs.

Per frame: encoder -> decoder_step (against the ring KV cache) -> relative
pose (SVD in float64) -> refiner (rotation residual) -> SE(3) chain, and the
dense head when asked. All buffers are preallocated once and bound through
IOBinding; the cache never moves (each step writes one slot in place).
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .package import ModelPackage, load_package
from .pinhole import focal_from_points
from .preprocess import fit_geometry, fit_to, to_rgb_float
from .runtime import RuntimeConfig, make_session
from .se3 import PoseChain, inv_T, make_T, so3_exp, svd_orthogonalize, transform_points
from .source import Frame
from .stepfilter import DEFAULT_TAU_S, StepLengthFilter
from .tracks import (
    TrackConfig,
    TrackImage,
    epipolar,
    klt_back,
    klt_tracks,
    off_axis_deg,
    refine_step,
    to_gray_u8,
    track_image,
    track_pinhole,
)

log = logging.getLogger(__name__)


@dataclass
class FrameResult:
    """One frame's outputs. Poses are float64, ``T_a_b`` maps b into a.

    ``T_world_cam`` ``[4, 4]`` camera-to-world; ``T_prev_cur`` ``[4, 4]``
    (None on the first frame after a reset); ``dw`` ``[3]`` refiner residual
    (rad); ``ds`` the refiner's log step-length residual (packages whose
    refiner corrects the length; the step was scaled by exp(ds));
    ``points_cam`` ``[H, W, 3]`` float32 in the camera frame (OpenCV
    axes, model units); ``conf`` ``[H, W]`` sigmoid confidence;
    ``points_world`` ``[H, W, 3]``; ``image`` ``[H, W, 3]`` the model input;
    ``descriptor`` ``[D]`` float32 mean of the encoder's patch tokens (place
    recognition, when asked for); ``tracks`` the track refinement's
    ``{tracks, used, rot_change_deg, T_model, focal_px}`` (when it ran:
    ``T_model`` the model's own ``T_prev_cur`` before it, ``focal_px`` the
    focal fitted to the previous frame's points that it used);
    ``step_length_raw`` the step's length before the step-length filter
    (when it ran; ``T_prev_cur`` carries the filtered one).
    """

    index: int
    timestamp: float | None
    T_world_cam: np.ndarray
    T_prev_cur: np.ndarray | None = None
    dw: np.ndarray | None = None
    ds: float | None = None
    points_cam: np.ndarray | None = None
    conf: np.ndarray | None = None
    points_world: np.ndarray | None = None
    image: np.ndarray | None = None
    descriptor: np.ndarray | None = None
    tracks: dict | None = None
    step_length_raw: float | None = None
    latency_ms: dict = field(default_factory=dict)


class DeviceBuffer:
    """A fixed float32 tensor in ORT-managed device memory (an OrtValue), bound
    by address. On CUDA this keeps the KV ring, the patch tokens and the dense
    tokens on the GPU: nothing of them crosses the bus per frame, and the
    addresses never change (what CUDA-graph capture needs)."""

    def __init__(self, shape, device: str = "cuda", device_id: int = 0):
        import onnxruntime as ort

        self.shape, self.device, self.device_id = list(shape), device, device_id
        self.value = ort.OrtValue.ortvalue_from_numpy(np.zeros(shape, np.float32), device, device_id)
        self.ptr = self.value.data_ptr()
        self.slot_bytes = int(np.prod(shape[1:])) * 4 if len(shape) > 1 else 4

    def slot(self, i: int) -> tuple[int, list[int]]:
        return self.ptr + i * self.slot_bytes, self.shape[1:]

    def fill_zero(self) -> None:
        self.value.update_inplace(np.zeros(self.shape, np.float32))

    def numpy(self) -> np.ndarray:
        return self.value.numpy()


class KVRing:
    """K slots of one frame's KV each (``[K, Lg, 2, heads, T, dh]``), K-1 valid.

    Frame n goes to slot ``n % K``: that slot holds frame n-K, which has just
    left the window, so it is masked invalid for the step that overwrites it.
    ``device`` other than None keeps the slots in device memory (DeviceBuffer).
    """

    def __init__(self, shape: list[int], dtype=np.float32, device: str | None = None, device_id: int = 0):
        self.K = shape[0]
        if device is None:
            self.buf = np.zeros(shape, dtype)  # zero-filled: masked slots stay finite
        else:
            self.buf = DeviceBuffer(shape, device, device_id)
        self.valid = np.zeros(self.K, np.float32)
        self.n = 0

    @property
    def slot(self) -> int:
        return self.n % self.K

    def begin(self) -> int:
        self.valid[self.slot] = 0.0
        return self.slot

    def commit(self) -> None:
        self.valid[self.slot] = 1.0
        self.n += 1

    def reset(self) -> None:
        if isinstance(self.buf, DeviceBuffer):
            self.buf.fill_zero()
        else:
            self.buf.fill(0)
        self.valid.fill(0)
        self.n = 0

    def n_valid(self) -> int:
        return int(self.valid.sum())


class _Bound:
    """One graph's session and IOBinding over caller-owned numpy buffers."""

    def __init__(self, path: Path, rc: RuntimeConfig):
        self.sess = make_session(path, rc)
        self.io = self.sess.io_binding()
        self._ios = {0: self.io}  # more than one: the encoder's two token slots
        self.inputs = [i.name for i in self.sess.get_inputs()]
        self.outputs = [o.name for o in self.sess.get_outputs()]
        self.ms_total = 0.0
        self.calls = 0

    def bind(self, inputs: dict, outputs: dict, key: int = 0) -> None:
        """Bind numpy arrays (host), DeviceBuffers, or (DeviceBuffer, slot) pairs
        by address, into binding ``key`` (each key its own IOBinding)."""
        io = self._ios.get(key)
        if io is None:
            io = self._ios[key] = self.sess.io_binding()
        for name, arr in inputs.items():
            io.bind_input(name, *self._where(arr, name))
        for name, arr in outputs.items():
            io.bind_output(name, *self._where(arr, name))

    def _where(self, arr, name: str):
        if isinstance(arr, tuple):  # (DeviceBuffer, slot index)
            buf, i = arr
            ptr, shape = buf.slot(i)
            return buf.device, buf.device_id, np.float32, shape, ptr
        if isinstance(arr, DeviceBuffer):
            return arr.device, arr.device_id, np.float32, arr.shape, arr.ptr
        self._check(arr, name)
        return "cpu", 0, np.float32, list(arr.shape), arr.ctypes.data

    @staticmethod
    def _check(arr: np.ndarray, name: str) -> None:
        # ORT writes bound outputs as contiguous bytes: a strided view would be corrupted.
        if not arr.flags.c_contiguous or arr.dtype != np.float32:
            raise RuntimeError(f"buffer {name!r} must be C-contiguous float32")

    def run(self, key: int = 0) -> float:
        t = time.perf_counter()
        self.sess.run_with_iobinding(self._ios[key])
        ms = (time.perf_counter() - t) * 1e3
        self.ms_total += ms
        self.calls += 1
        return ms


class StreamingReconstructor:
    """Streaming ABot-Recon over an ONNX model package.

    ``provider``: cpu | cuda | tensorrt | migraphx | rocm. ``pose_only`` skips
    the dense head; ``dense_every=n`` runs it on every n-th frame. ``color``
    says what the frames are (rgb, bgr, gray); ``refiner=False`` skips the
    rotation refiner; ``descriptors=True`` fills ``FrameResult.descriptor``
    (loop closure). ``track_refine``: "rotation" | "direction" | "full" | a
    ``TrackConfig`` corrects each relative pose with KLT tracks lifted by the previous
    frame's depth (``abot_edge.tracks``); it runs the dense head on every
    frame (its outputs still follow ``pose_only`` / ``dense_every``).
    ``step_smooth_s``: the step-length filter's time constant in seconds
    (``abot_edge.stepfilter``; None or 0: each step keeps the length it came
    with; "auto": the package's own ``step_smooth_s``, else
    ``stepfilter.DEFAULT_TAU_S``, as ``run`` does). ``focal_px``: the
    camera's focal length in the pixels of the frames fed (fx of a pinhole,
    after any undistortion); the track solve then works at that focal fitted
    to the input, else at the focal the model's point map implies, which is
    ~155 px of the 224x126 input (a ~70-deg camera) whatever the camera
    (docs/evaluation.md). Memory is fixed at construction: nothing grows
    with the length of the stream.
    """

    def __init__(
        self,
        model_dir: str | Path,
        provider: str = "cpu",
        pose_only: bool = False,
        dense_every: int = 1,
        threads: int | None = None,
        fallback_to_cpu: bool = False,
        color: str = "rgb",
        keep_image: bool = False,
        verify_checksums: bool = True,
        device_buffers: str | None = "auto",
        descriptors: bool = False,
        refiner: bool = True,
        track_refine: str | TrackConfig | None = None,
        step_smooth_s: float | str | None = None,
        focal_px: float | None = None,
    ):
        if dense_every < 1:
            raise ValueError(f"{dense_every=} must be >= 1")
        if isinstance(track_refine, str):
            track_refine = TrackConfig(mode=track_refine)
        self.track_cfg: TrackConfig | None = track_refine
        self.package: ModelPackage = load_package(model_dir, verify_checksums=verify_checksums)
        if step_smooth_s == "auto":
            own = self.package.step_smooth_s
            step_smooth_s = DEFAULT_TAU_S if own is None else own
        self.step_filter = StepLengthFilter(step_smooth_s) if step_smooth_s else None
        if focal_px is not None and not (np.isfinite(focal_px) and focal_px > 0):
            raise InputError(f"{focal_px=} must be a positive number of pixels (None: the model's own)")
        self.focal_px: float | None = None
        self.set_focal(focal_px)
        if track_refine is not None and track_refine.window_scale_tau_s > 0 and self.step_filter is None:
            raise InputError("the window's scale (window_scale_tau_s) is a gain in the step filter: set step_smooth_s")
        self.rc = RuntimeConfig(provider=provider, threads=threads, fallback_to_cpu=fallback_to_cpu)
        self.pose_only = pose_only
        self.dense_every = dense_every
        self.color = color
        self.keep_image = keep_image
        self.descriptors = descriptors
        pkg = self.package
        self.H, self.W, self.K = pkg.height, pkg.width, pkg.window
        g = pkg.graphs
        self._enc = _Bound(g["encoder"].path, self.rc)
        self._dec = _Bound(g["decoder_step"].path, self.rc)
        self._dense = None if pose_only and track_refine is None else _Bound(g["dense_head"].path, self.rc)
        # refiner=False runs the package without its rotation refiner (ablations, A/B)
        self._ref = _Bound(g["refiner"].path, self.rc) if pkg.has_refiner and refiner else None
        # Where the cache and the dense tokens live: "cuda" when the CUDA or
        # TensorRT provider is really active (nothing crosses the bus per
        # frame), host numpy otherwise. "cpu" forces the DeviceBuffer code
        # path on CPU (tests it there).
        active = self._dec.sess.get_providers()[0]
        if device_buffers == "auto":
            gpu = active in ("CUDAExecutionProvider", "TensorrtExecutionProvider")
            device_buffers = "cuda" if gpu else None
        if active in ("MIGraphXExecutionProvider", "ROCMExecutionProvider"):
            log.info("provider %s: KV ring in host memory (ORT copies it per step on this EP)", active)
        self.device_buffers = device_buffers
        self.provider_active = active
        d_in, d_out = g["decoder_step"].inputs, g["decoder_step"].outputs
        z = lambda shape: np.zeros(shape, np.float32)  # noqa: E731
        # Two slots of encoder input and output: frame n uses slot n % 2, so
        # stream() can encode frame n + 1 while frame n's decoder step reads
        # its tokens. Early-fusion packages also take the previous frame (the
        # other slot's image; the frame itself after a reset).
        self._stem_prev = "image_prev" in g["encoder"].inputs
        self._images = [z(g["encoder"].inputs["image"]), z(g["encoder"].inputs["image"])]
        dev = (lambda shape: DeviceBuffer(shape, device_buffers)) if device_buffers else z  # noqa: E731
        self._tokens = [dev(g["encoder"].outputs["patch_tokens"]), dev(g["encoder"].outputs["patch_tokens"])]
        self.ring = KVRing(d_in["kv_cache"], device=device_buffers)
        self._hidden = [dev(d_out["hidden"]), dev(d_out["hidden"])]  # ping-pong: this frame, previous frame
        self._z = [z(d_out["z"]), z(d_out["z"])]
        self._q = z(d_out["q"])
        self._rot9 = z(d_out["rot9"])
        self._trans = z(d_out["trans"])
        self._points = z(g["dense_head"].outputs["points"])
        self._conf = z(g["dense_head"].outputs["conf"])
        if self._ref is not None:
            r_in = g["refiner"].inputs
            self._f_hist = z(r_in["f_hist"])
            self._f_valid = z(r_in["f_valid"])
            self._dw = z(g["refiner"].outputs["dw"])
            self._f = z(g["refiner"].outputs["f"])
            # the length head's log-length residual (0 from a refiner without the head)
            self._ds = z(g["refiner"].outputs["ds"])
            self._length_head = bool(pkg.config.get("refiner_scale", False))
        for slot in (0, 1):
            enc_in = {"image": self._images[slot]}
            if self._stem_prev:
                enc_in["image_prev"] = self._images[1 - slot]
            self._enc.bind(enc_in, {"patch_tokens": self._tokens[slot]}, key=slot)
        if self._dense is not None:
            self._dense_out = {"points": self._points, "conf": self._conf}
        self.chain = PoseChain()
        self.stats = {
            "frames": 0,
            "skipped": 0,
            "size_changes": 0,
            "dense_frames": 0,
            "track_fallbacks": 0,
            "track_steps_shrunk": 0,
            "track_anchored": 0,
            "track_rescued": 0,
            "track_rotation_from_previous": 0,
            "track_direction_from_previous": 0,
            "track_direction_from_tracks": 0,
            "track_window_depth": 0,
        }
        # whether the last frame was tracked on its whole view (TrackConfig.whole_view); None before one
        self.track_whole_view: bool | None = None
        self._track_prev: tuple[TrackImage, np.ndarray, float] | None = None  # track image, depth, focal of frame n-1
        # the chain's last step (TrackConfig.rotation_previous, direction_previous)
        self._step_prev: np.ndarray | None = None
        self._gray_prev: TrackImage | None = None  # the last admitted frame's track image
        # the window depth (TrackConfig.window_frames = K): the track images of
        # the last admitted frames (K + 2: one may be a frame read ahead and
        # dropped) and the chain's poses of the last K + 1 processed ones
        k = self.track_cfg.window_frames if self.track_cfg is not None else 0
        self._gray_back: deque = deque(maxlen=k + 2 if k else 0)
        self._pose_back: deque = deque(maxlen=k + 1 if k else 0)
        # the step filter's log gain on the window's last k steps (TrackConfig.window_scale_tau_s; none when off)
        scaled = self.track_cfg is not None and self.track_cfg.window_scale_tau_s > 0
        self._gain_back: deque = deque(maxlen=k if scaled else 0)
        # KLT of frame n-1 -> n runs on this thread while the graphs run (OpenCV
        # and onnxruntime release the GIL). On 2 cores the sessions keep both
        # threads: 36.9 fps for the whole pipeline against 34.1 with one
        # (bench --pipeline, same sitting)
        self._track_pool = None
        if track_refine is not None:
            from concurrent.futures import ThreadPoolExecutor

            self._track_pool = ThreadPoolExecutor(1, thread_name_prefix="abot-klt")
        self._track_ms, self._track_calls = 0.0, 0
        self._stream_pools = None  # stream()'s encoder and dense-head threads, made on first use
        self._streaming = False
        self._last_ts: float | None = None  # the last processed frame's (the step filter's interval)
        self._admit_ts: float | None = None  # the last admitted frame's (the order check)
        self._last_size: tuple[int, int] | None = None
        self.index = 0

    # -------------------------------------------------------------- control
    def set_focal(self, focal_px: float | None) -> None:
        """The camera's focal (``focal_px`` as the constructor takes it) from
        the next frame admitted on: for a camera whose calibration is known
        only once it is open. None: the model's own from then on."""
        if focal_px is not None and not (np.isfinite(focal_px) and focal_px > 0):
            raise InputError(f"{focal_px=} must be a positive number of pixels (None: the model's own)")
        self.focal_px = None if focal_px is None else float(focal_px)
        self._focal_in: float | None = None  # focal_px fitted to the input, for frames of _focal_size
        self._focal_size: tuple[int, int] | None = None

    def reset(self) -> None:
        """Start a new stream: empty cache, identity pose, frame index 0."""
        if self._streaming:
            raise InputError("reset() while stream() is running: close the stream first")
        self.ring.reset()
        for b in (*self._hidden, *self._z):
            b.fill_zero() if isinstance(b, DeviceBuffer) else b.fill(0)
        if self._ref is not None:
            self._f_hist.fill(0)
            self._f_valid.fill(0)
        self.chain.reset()
        if self.step_filter is not None:
            self.step_filter.reset()
        self._track_prev = None
        self._step_prev = None
        self._gray_prev = None
        self._gray_back.clear()
        self._pose_back.clear()
        self._gain_back.clear()
        self._last_ts = self._admit_ts = None
        self._last_size = None
        self.index = 0

    def close(self) -> None:
        self._enc = self._dec = self._dense = self._ref = None
        for pool in (self._track_pool, *(self._stream_pools or ())):
            if pool is not None:
                pool.shutdown(wait=True)
        self._track_pool = self._stream_pools = None

    def __enter__(self) -> StreamingReconstructor:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def reset_latency(self) -> None:
        """Start the per-stage timers of ``graph_latency_ms`` again (after a warm-up)."""
        for b in (self._enc, self._dec, self._dense, self._ref):
            if b is not None:
                b.ms_total, b.calls = 0.0, 0
        self._track_ms, self._track_calls = 0.0, 0

    def window_scale_gain(self) -> float | None:
        """The gain the window depth has put on the model's step length
        (``TrackConfig.window_scale_tau_s``), None before its first
        measurement or where it is off."""
        f = self.step_filter
        on = self.track_cfg is not None and self.track_cfg.window_scale_tau_s > 0
        return float(np.exp(f.log_gain)) if on and f is not None and f.gain_measured else None

    def graph_latency_ms(self) -> dict[str, float]:
        out = {}
        for name, b in (
            ("encoder", self._enc),
            ("decoder_step", self._dec),
            ("dense_head", self._dense),
            ("refiner", self._ref),
        ):
            if b is not None and b.calls:
                out[name] = b.ms_total / b.calls
        if self._track_calls:
            out["tracks"] = self._track_ms / self._track_calls
        return out

    # ----------------------------------------------------------------- step
    def prepare(self, image) -> np.ndarray:
        """Validate and convert a frame to the model input ``[H, W, 3]``
        float32 (raises ``InputError``; never touches the stream state)."""
        return self._prepare(image)[0]

    def _prepare(self, image) -> tuple[np.ndarray, TrackImage | None]:
        """The model input and the grey image the tracks run on
        (``tracks.track_image``: the frame at ``TrackConfig.scale_for`` times
        the input's size, its whole field of view or the input's window;
        ``None`` without track refinement)."""
        rgb = to_rgb_float(image, self.color)
        fit = self.package.input_fit
        frame = fit_to(rgb, self.H, self.W, fit)
        if self.track_cfg is None:
            return frame, None
        cfg = self.track_cfg
        h, w = rgb.shape[:2]
        self.track_whole_view = cfg.whole_view(h, w, self.H, self.W, fit)
        if not self.track_whole_view and cfg.scale_for(h, w, self.H, self.W) == 1:
            return frame, TrackImage(to_gray_u8(frame))  # the input itself: no second resize
        return frame, track_image(rgb, self.H, self.W, fit, cfg)

    def step(self, image, timestamp: float | None = None, dense: bool | None = None) -> FrameResult:
        """Process one frame. Bad input raises ``InputError`` and leaves the
        stream exactly as it was (the caller counts the skip and goes on).
        ``dense`` overrides the ``dense_every`` schedule for this frame."""
        if self._enc is None:
            raise InputError("step() after close()")
        if self._streaming:
            raise InputError("step() while stream() is running: one frame feed at a time")
        frame, gray, focal = self._admit(image, timestamp)
        slot = self.index % 2
        klt = self._submit_back(self._submit_tracks(gray, focal))
        lat = {"encoder": self._encode(frame, slot, first=self.index == 0)}
        cur, T_prev_cur, dw, ds = self._decode(slot, lat)
        res, want = self._pose(T_prev_cur, dw, ds, slot, gray, klt, frame, timestamp, lat, dense)
        if self._dense is not None and (want or self.track_cfg is not None):
            self._dense_outputs(res, cur, gray, focal, want)
        return res

    def stream(self, frames: Iterable, limit: int | None = None) -> Iterator[tuple[object, FrameResult]]:
        """Process a feed of frames with one frame of lookahead: frame n + 1
        is read, fitted and encoded (and its tracks started) on a worker
        thread while frame n's decoder step runs, and frame n's dense head
        runs on another beside frame n + 1's decoder step. On 2 cores that
        keeps both busy with one thread per session (``threads=1``; figures
        in ``docs/evaluation.md``). The results are those of ``step``, in
        order; each comes out once the next frame's decoder step has run
        (one frame later than ``step`` would give it), so use it where the
        frames are already there (files, recordings) or where the camera is
        faster than the model.

        ``frames``: images, ``(image, timestamp)`` or ``(image, timestamp,
        tag)`` tuples, or source ``Frame``s (tag: its ``index``); yields
        ``(tag, FrameResult)`` (tag: the item's position in the feed unless
        given). A bad frame is logged and counted (``stats["skipped"]``) and
        the feed goes on; ``limit``: stop reading after that many good frames.
        An error from the feed itself comes out after the frames before it. A
        consumer that stops early: the frame read ahead is dropped (as if it
        had not come), the frame processed but not yet handed over is in the
        chain. ``step``, ``reset`` and a second ``stream`` raise until this
        one is exhausted or closed."""
        if self._enc is None:
            raise InputError("stream() after close()")
        if self._streaming:
            raise InputError("stream() while another stream() is running")
        from concurrent.futures import ThreadPoolExecutor

        if self._stream_pools is None:
            self._stream_pools = (
                ThreadPoolExecutor(1, thread_name_prefix="abot-enc"),
                ThreadPoolExecutor(1, thread_name_prefix="abot-dense"),
            )
        enc_pool, dense_pool = self._stream_pools
        feed = iter(frames)
        pos = [0, self.index]  # items read, frames admitted (the encoder's slot)
        stop = None if limit is None else self.index + limit

        def encode_next():  # on the encoder thread: the next admitted frame, encoded; None at the end
            if stop is not None and pos[1] >= stop:
                return None
            for item in feed:
                pos[0] += 1
                image, ts, tag = _unpack_item(item, pos[0] - 1)
                try:
                    frame, gray, focal = self._admit(image, ts)
                except InputError as e:
                    log.warning("frame %s skipped: %s", tag, e)
                    continue
                slot, first = pos[1] % 2, pos[1] == 0
                pos[1] += 1
                klt = self._submit_tracks(gray, focal)
                return tag, ts, frame, gray, focal, slot, klt, self._encode(frame, slot, first)
            return None

        self._streaming = True
        last = (self._gray_prev, self._admit_ts)  # the last processed frame's track image and timestamp
        nxt = enc_pool.submit(encode_next)
        pending = None  # (tag, result, dense-head future) of the frame before
        try:
            while True:
                try:
                    item = nxt.result()
                except Exception:  # the feed's own error (Ctrl-C in this thread goes to the finally)
                    nxt = None
                    if pending is not None:  # the frames before the feed's error come out first
                        done, pending = pending, None
                        yield _settled(done)
                    raise
                if item is None:
                    break
                tag, ts, frame, gray, focal, slot, klt, enc_ms = item
                klt = self._submit_back(klt)  # the previous frame's pose is in the chain now
                last = (gray, ts if ts is not None else last[1])
                nxt = enc_pool.submit(encode_next)
                lat = {"encoder": enc_ms}
                cur, T_prev_cur, dw, ds = self._decode(slot, lat)
                done = None
                if pending is not None:  # the previous frame's depth: this frame's tracks lift with it
                    done, pending = _settled(pending), None
                res, want = self._pose(T_prev_cur, dw, ds, slot, gray, klt, frame, ts, lat, None)
                job = None
                if self._dense is not None and (want or self.track_cfg is not None):
                    job = dense_pool.submit(self._dense_outputs, res, cur, gray, focal, want)
                pending = (tag, res, job)
                if done is not None:
                    yield done
            if pending is not None:
                done, pending = pending, None
                yield _settled(done)
        finally:
            # what is in flight finishes (a graph run cannot be cancelled) before the state is free
            try:
                read_ahead = _quiet_result(nxt)
                _quiet_result(pending[2] if pending is not None else None)
                if read_ahead is not None:  # a frame read ahead and never processed: as if it had not come
                    self._gray_prev, self._admit_ts = last
                    if read_ahead[3] is not None and self._gray_back:
                        self._gray_back.pop()
            finally:
                self._streaming = False

    def _admit(self, image, timestamp: float | None) -> tuple[np.ndarray, np.ndarray | None, float | None]:
        """Check a frame's timestamp and prepare it (``_prepare``); a bad one
        raises ``InputError`` and is counted as skipped, the stream untouched.
        -> (input frame, track image, the camera's focal fitted to the input
        or None)."""
        if timestamp is not None:
            if not np.isfinite(timestamp):
                self.stats["skipped"] += 1
                raise InputError(f"{timestamp=} is not finite")
            if self._admit_ts is not None and timestamp <= self._admit_ts:
                self.stats["skipped"] += 1
                raise InputError(f"{timestamp=} is not after the previous frame's {self._admit_ts}; frame dropped")
        try:
            frame, gray = self._prepare(image)
        except InputError:
            self.stats["skipped"] += 1
            raise
        size = np.shape(image)[:2]
        if self._last_size is not None and size != self._last_size:
            self.stats["size_changes"] += 1
        if self.focal_px is not None and size != self._focal_size:
            _, _, new_w, _, _ = fit_geometry(size[0], size[1], self.H, self.W, self.package.input_fit)
            self._focal_in, self._focal_size = self.focal_px * new_w / size[1], size
        self._last_size = size
        self._admit_ts = timestamp if timestamp is not None else self._admit_ts
        return frame, gray, None if self.focal_px is None else self._focal_in

    def _submit_tracks(self, gray, focal: float | None = None):
        """Start the KLT tracks from the previous admitted frame to this one
        on the tracks' thread (None on the first frame and after a reset),
        and after them their essential matrix (``tracks.epipolar``: the part
        of the tracks' direction test that does not need the model) at this
        frame's focal (``_admit``'s; with the model's focal only when
        stepping, where the previous frame's is already known; in
        ``stream()`` its dense head has not run yet, and the solve computes
        the essential matrix itself): ``(tracks' future, previous track
        image, the one window_frames before it or None, scale, essential
        matrix's future or None)`` for ``_submit_back``."""
        klt = None
        if gray is not None and self._gray_prev is not None:
            K = self.track_cfg.window_frames
            old = self._gray_back[-(K + 1)] if K and len(self._gray_back) >= K + 1 else None
            fwd = self._track_pool.submit(klt_tracks, self._gray_prev, gray, self.track_cfg)
            geo = None
            prev = self._track_prev
            f = focal if focal is not None else (prev[2] if prev is not None and not self._streaming else None)
            if self.track_cfg.direction == "tracks" and f is not None:
                pin = track_pinhole(f, self.H, self.W)
                geo = self._track_pool.submit(lambda: epipolar(*fwd.result(), pin))
            klt = (fwd, self._gray_prev, old, geo)
        self._gray_prev = gray
        if gray is not None and self._gray_back.maxlen:
            self._gray_back.append(gray)
        return klt

    def _submit_back(self, klt):
        """Once the previous frame's pose is in the chain: where the camera
        moved at least ``window_min_angle_deg`` off its axis over the window,
        the previous frame's corners tracked back ``window_frames`` frames on
        the tracks' thread after its tracks (forwards nothing is tracked back:
        neither the solve nor the window's scale would use it). ->
        ``(tracks' future, back future or None, T_old_prev, essential
        matrix's future or None)``."""
        if klt is None:
            return None
        fwd, g_prev, old, geo = klt
        if old is None or len(self._pose_back) < self._pose_back.maxlen:
            return fwd, None, None, geo
        T_op = inv_T(self._pose_back[0]) @ self._pose_back[-1]
        if off_axis_deg(T_op[:3, 3]) < self.track_cfg.window_min_angle_deg:
            return fwd, None, None, geo
        cfg = self.track_cfg
        back = self._track_pool.submit(lambda: klt_back(g_prev, old, fwd.result()[0], cfg))
        return fwd, back, T_op, geo

    def _encode(self, frame: np.ndarray, slot: int, first: bool) -> float:
        """The encoder on ``frame`` into token slot ``slot``; -> its ms."""
        self._images[slot][0] = frame.transpose(2, 0, 1)
        if self._stem_prev and first:
            self._images[1 - slot][:] = self._images[slot]
        return self._enc.run(key=slot)

    def _decode(self, slot: int, lat: dict):
        """The decoder step on token slot ``slot`` against the ring, and the
        relative pose from it (None on the first frame after a reset)."""
        n = self.index
        cur, prev = self._hidden[n % 2], self._hidden[(n - 1) % 2]
        z_cur, z_prev = self._z[n % 2], self._z[(n - 1) % 2]
        ring = self.ring
        i = ring.begin()
        self._dec.bind(
            {"patch_tokens": self._tokens[slot], "kv_cache": ring.buf, "kv_valid": ring.valid, "z_prev": z_prev},
            {
                "kv_new": (ring.buf, i) if isinstance(ring.buf, DeviceBuffer) else ring.buf[i],
                "hidden": cur,
                "z": z_cur,
                "q": self._q,
                "rot9": self._rot9,
                "trans": self._trans,
            },
        )
        lat["decoder_step"] = self._dec.run()
        self.ring.commit()
        T_prev_cur = dw = ds = None
        if n > 0:
            T_prev_cur, dw, ds = self._relative_pose(prev, cur, lat)
        return cur, T_prev_cur, dw, ds

    def _pose(self, T_prev_cur, dw, ds, slot, gray, klt, frame, timestamp, lat, dense) -> tuple[FrameResult, bool]:
        """The step's tracks and filter, the chain, this frame's result (its
        dense outputs still to come) and whether they are wanted; the stream
        moves on by one frame."""
        n = self.index
        track_info = None
        if self.track_cfg is not None:
            T_prev_cur, track_info = self._with_tracks(T_prev_cur, gray, klt, lat)
        step_raw = None
        if self.step_filter is not None and T_prev_cur is not None:
            T_prev_cur, step_raw = self._filter_step(T_prev_cur, track_info, timestamp)
        T_world_cam = self.chain.T_world_cur.copy() if T_prev_cur is None else self.chain.push(T_prev_cur)
        self._step_prev = T_prev_cur
        if self._pose_back.maxlen:
            self._pose_back.append(T_world_cam.copy())
        res = FrameResult(
            index=n,
            timestamp=timestamp,
            T_world_cam=T_world_cam,
            T_prev_cur=T_prev_cur,
            dw=dw,
            ds=ds,
            tracks=track_info,
            step_length_raw=step_raw,
            latency_ms=lat,
        )
        if self.descriptors:
            tok = self._tokens[slot]
            tok = tok.numpy() if isinstance(tok, DeviceBuffer) else tok
            res.descriptor = tok[0].mean(0)
        want = not self.pose_only and (n % self.dense_every == 0 if dense is None else dense)
        if self.keep_image:
            res.image = frame
        self._last_ts = timestamp if timestamp is not None else self._last_ts
        self.index += 1
        self.stats["frames"] += 1
        return res, want

    def _dense_outputs(self, res: FrameResult, cur, gray, focal: float | None, want: bool) -> None:
        """The dense head on this frame's hidden tokens: the point map and
        confidence into ``res`` when wanted, and the depth and focal (the
        camera's fitted to this frame's input, from ``_admit``; None: the
        model's) the next frame's tracks lift their corners with."""
        self._dense.bind({"hidden": cur}, self._dense_out)
        res.latency_ms["dense_head"] = self._dense.run()
        conf = 1.0 / (1.0 + np.exp(-self._conf[0]))
        if self.track_cfg is not None:
            # the camera's own focal, else the model's, fitted to its points (the confident ones)
            if focal is None:
                focal = focal_from_points(self._points[0], conf >= 0.25 * np.median(conf))
            self._track_prev = (gray, self._points[0][..., 2].copy(), focal)
        if want:
            res.points_cam = self._points[0].copy()
            res.conf = conf
            res.points_world = transform_points(res.T_world_cam, res.points_cam)
            self.stats["dense_frames"] += 1

    def _relative_pose(self, prev, cur, lat: dict) -> tuple[np.ndarray, np.ndarray | None, float | None]:
        """The pose head's step, corrected by the refiner (its rotation
        residual dw and, with a length head, the log-length residual ds);
        the refiner's feature history moves on by one frame."""
        R = svd_orthogonalize(self._rot9[0].astype(np.float64))
        t = self._trans[0].astype(np.float64)
        dw = ds = None
        if self._ref is not None:
            r_in = {
                "q": self._q,
                "hidden_prev": prev,
                "hidden": cur,
                "f_hist": self._f_hist,
                "f_valid": self._f_valid,
                "trans": self._trans,
            }
            self._ref.bind(r_in, {"dw": self._dw, "f": self._f, "ds": self._ds})
            lat["refiner"] = self._ref.run()
            dw = self._dw[0].astype(np.float64)
            R = R @ so3_exp(dw)
            if self._length_head:  # a refiner without the head gives ds = 0: the step stays as it is
                ds = float(self._ds[0, 0])
                t = t * np.exp(ds)
            self._f_hist[:-1] = self._f_hist[1:]
            self._f_valid[:-1] = self._f_valid[1:]
            self._f_hist[-1] = self._f[0]
            self._f_valid[-1] = 1.0
        return make_T(R, t), dw, ds

    def _with_tracks(self, T_prev_cur, gray, klt, lat: dict) -> tuple[np.ndarray | None, dict | None]:
        """The model's step refined by the KLT tracks (tracked beside the
        graphs: ``klt``), with the previous frame's depth and focal."""
        t0 = time.perf_counter()
        fwd, back, T_op, geo = klt if klt is not None else (None, None, None, None)
        tracks = fwd.result() if fwd is not None else None  # waits only when the graphs were quicker
        window = (*back.result(), T_op) if back is not None else None
        # an essential matrix that failed on the thread is computed again by the solve
        geometry = _quiet_result(geo)
        track_info = None
        if T_prev_cur is not None and self._track_prev is not None:
            g_prev, z_prev, f_prev = self._track_prev
            T_model = T_prev_cur
            # the previous step's rotation, and its direction in this step's first camera
            S = self._step_prev
            d_prev, R_prev = (None, None) if S is None else (S[:3, :3].T @ S[:3, 3], S[:3, :3])
            T_prev_cur, track_info = refine_step(
                g_prev, gray, z_prev, f_prev, T_model, self.track_cfg, tracks, window, d_prev, geometry, R_prev
            )
            track_info.update(T_model=T_model, focal_px=f_prev)
            self.stats["track_fallbacks"] += int(track_info["used"] == 0)
            self.stats["track_steps_shrunk"] += int("length_scale" in track_info)
            self.stats["track_anchored"] += int(track_info["anchored"] > 0)
            self.stats["track_rescued"] += int("rescued" in track_info)
            self.stats["track_rotation_from_previous"] += int(track_info["rotation_from_previous"])
            self.stats["track_direction_from_previous"] += int(track_info["direction_from_previous"])
            self.stats["track_direction_from_tracks"] += int(track_info["direction_from_tracks"])
            self.stats["track_window_depth"] += int(track_info["window_points"] > 0)
        lat["tracks"] = (time.perf_counter() - t0) * 1e3
        self._track_ms += lat["tracks"]
        self._track_calls += 1
        return T_prev_cur, track_info

    def _filter_step(self, T: np.ndarray, track_info: dict | None, timestamp: float | None) -> tuple[np.ndarray, float]:
        """The step-length filter on this frame's step: it sees the length
        before the parallax check's factor (a stop is the check's to show)
        and the interval from the timestamps; the direction stays."""
        length = float(np.linalg.norm(T[:3, 3]))
        info = track_info or {}
        shrink = float(info.get("length_scale", 1.0))
        before = float(info.get("step_before_check_m", length))  # a zero factor leaves no length to divide
        dt = timestamp - self._last_ts if timestamp is not None and self._last_ts is not None else None
        tau = self.track_cfg.window_scale_tau_s if self.track_cfg is not None else 0.0
        if tau > 0 and "window_scale" in info and self._gain_back:
            self.step_filter.rescale(info["window_scale"], dt, tau, float(np.mean(self._gain_back)))
        smooth = self.step_filter.update(before, dt)
        if self._gain_back.maxlen:
            self._gain_back.append(self.step_filter.log_gain)
        if length > 0:
            T = T.copy()
            T[:3, 3] *= smooth * shrink / length
        return T, length


def _settled(pending: tuple) -> tuple[object, FrameResult]:
    """A ``stream()`` frame's (tag, result) once its dense head has run."""
    tag, res, job = pending
    if job is not None:
        job.result()
    return tag, res


def _quiet_result(future):
    """A future's result, None for no future or one that failed (the error
    that ended the stream is the one raised; a Ctrl-C while waiting is not
    swallowed)."""
    if future is None:
        return None
    try:
        return future.result()
    except Exception:  # noqa: BLE001
        return None


def _unpack_item(item, position: int) -> tuple[object, float | None, object]:
    """A ``stream()`` feed item -> (image, timestamp or None, tag)."""
    if isinstance(item, Frame):
        return item.image, item.t_ns * 1e-9, item.index
    if isinstance(item, tuple):
        if len(item) == 2:
            return item[0], item[1], position
        if len(item) == 3:
            return item
        n = len(item)
        raise InputError(f"a stream() item is an image, (image, timestamp) or (image, timestamp, tag), not {n} values")
    return item, None, position


def lookahead_threads(pose_only: bool, track_refine, threads: int | None = None) -> int | None:
    """Threads per session for ``stream()``: ``threads`` when the caller
    says; else one where the dense head runs (the encoder and the dense head
    on one core, the decoder step on the other), the default where it does
    not (pose-only without tracks: the decoder step is the longest part and
    takes both). Measured in docs/evaluation.md's speed section."""
    if threads:
        return threads
    return 1 if (not pose_only or track_refine is not None) else None
