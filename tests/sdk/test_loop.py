"""Loop closure: retrieval, verification geometry, pose graph, the
non-blocking frontend, and end-to-end on the simulated camera."""

import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gtsam")
pytest.importorskip("faiss")

from abot_edge.loop import (  # noqa: E402
    LoopClosure,
    LoopConfig,
    LoopEdge,
    PlaceIndex,
    focal_from_points,
    fundamental_inliers,
    judge,
    optimise_pose_graph,
    pnp_on_points,
    points_on_rays,
)
from abot_edge.reconstructor import FrameResult  # noqa: E402
from abot_edge.se3 import inv_T, make_T, so3_exp, so3_log  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "models" / "default"


def rot_deg(R):
    return float(np.degrees(np.linalg.norm(so3_log(R))))


# ------------------------------------------------------------------ retrieval
def test_place_index_exclusion_whitening_and_sequence_score():
    rng = np.random.default_rng(0)
    cfg = LoopConfig(whiten_after=20, seq_len=3, top_k=5)
    idx = PlaceIndex(cfg)
    common = 5.0 * rng.standard_normal(32)  # the shared direction raw pooled features have
    places = rng.standard_normal((10, 32))
    ids = [idx.add(common + places[k % 10] + 0.05 * rng.standard_normal(32)) for k in range(40)]
    assert ids == list(range(40)) and idx.ready and idx.fits == 2  # fitted at 20, refitted at 40
    # keyframe 35 shows place 5: the same place was seen at 5, 15, 25
    for last in (30, 20, 12):
        cands = idx.query(35, last)
        assert cands and all(j <= last for j, *_ in cands)  # the exclusion window is never searched
        assert cands[0][0] % 10 == 5 and cands[0][2] > 0.8  # (j, score, sequence score, single score)
        assert idx.seq_score(35, cands[0][0] - 1) < 0.3  # one keyframe off: other places
    # whitening removes the common direction: raw cosines are all ~1, whitened ones are not
    assert np.abs(idx.white[0] @ idx.white[1]) < 0.5
    assert idx.query(35, -1) == []


# ---------------------------------------------------------------- geometry
def _pinhole_points(H=60, W=100, f=80.0, seed=0):
    rng = np.random.default_rng(seed)
    z = rng.uniform(2, 6, (H, W))
    return points_on_rays(z, f), z


def test_focal_from_points_recovers_the_pinhole():
    pts, _ = _pinhole_points(f=83.5)
    assert focal_from_points(pts, np.ones(pts.shape[:2], bool)) == pytest.approx(83.5, rel=1e-5)
    assert np.isnan(focal_from_points(pts, np.zeros(pts.shape[:2], bool)))


def test_pnp_on_true_depth_recovers_the_relative_pose():
    """PnP of frame 2 on frame 0's true depth, over six drives (a ~0.6 m forward
    step at 224x126): the rotation to < 0.5 deg every time; the translation's
    error spreads with the view (2-26% of the step, measured), so its median
    is held to 12%."""
    from abot_sim import SimCamera

    errs = []
    for seed in range(3, 9):
        cam = SimCamera("street", "drive", n_frames=10, width=224, height=126, seed=seed)
        a, b = cam.frame_with_gt(0), cam.frame_with_gt(2)
        f = cam.K[0, 0]
        pts = points_on_rays(a["depth"], f)
        T_b_a, info = pnp_on_points(a["image"], b["image"], pts, a["depth"] > 0, f)
        true = inv_T(b["T_world_cam"]) @ a["T_world_cam"]
        assert T_b_a is not None and info["inliers"] >= LoopConfig().min_inliers, seed
        assert rot_deg(T_b_a[:3, :3].T @ true[:3, :3]) < 0.5, seed
        errs.append(np.linalg.norm(T_b_a[:3, 3] - true[:3, 3]) / max(np.linalg.norm(true[:3, 3]), 0.1))
    assert np.median(errs) < 0.12 and max(errs) < 0.35, errs
    # another place entirely: no geometric agreement
    c = SimCamera("street", "drive", n_frames=10, width=224, height=126, seed=99).frame_with_gt(0)
    T_bad, info_bad = pnp_on_points(a["image"], c["image"], pts, a["depth"] > 0, f)
    assert T_bad is None or info_bad["inliers"] < LoopConfig().min_inliers


# ------------------------------------------------------- the verifier's gates
# a true 7-Scenes revisit as the verifier measured it (frames 543 and 300,
# 0.23 m and 11 deg apart): every gate passes
PASSING = {
    "pnp_found": True,
    "inliers_fwd": 34,
    "inliers_bwd": 29,
    "rot_disagree_deg": 3.07,
    "trans_disagree_depth": 0.05,
    "model_pnp_rot_deg": 9.27,
    "ncc": 0.85,
    "overlap": 0.93,
}


@pytest.mark.parametrize(
    "change, reason",
    [
        ({"inliers_fwd": 7}, "too few PnP inliers"),  # a false pair's best forward count (measured)
        ({"inliers_bwd": 0}, "too few PnP inliers"),
        ({"pnp_found": False}, "too few PnP inliers"),
        ({"rot_disagree_deg": 12.0}, "rotation disagreement"),
        ({"trans_disagree_depth": 0.4}, "translation disagreement"),
        ({"model_pnp_rot_deg": 150.0}, "model disagrees with PnP"),  # PnP found a mirror of the place
        ({"ncc": 0.4}, "photometric"),  # false pairs: NCC <= 0.51 (measured)
        ({"overlap": 0.1}, "overlap"),
    ],
)
def test_each_gate_rejects_alone(change, reason):
    """Each check of the verifier rejects a pair by itself: with that one
    measurement out of bounds and all the others those of a true revisit,
    the pair is rejected for that reason and no other."""
    cfg = LoopConfig()
    assert judge(PASSING, cfg) == []
    assert judge({**PASSING, **change}, cfg) == [reason]


def test_fundamental_precheck_separates_a_revisit_from_another_place():
    """The cheap pre-check before the model runs: two views of one place
    (a second pass of the loop scene) share many fundamental-matrix inliers,
    two places do not."""
    from abot_sim import SimCamera

    cam = SimCamera("loop", n_frames=300, width=224, height=126, seed=1_000_123)
    same = fundamental_inliers(cam.frame_with_gt(291)["image"], cam.frame_with_gt(30)["image"])
    other = fundamental_inliers(cam.frame_with_gt(291)["image"], cam.frame_with_gt(150)["image"])
    cfg = LoopConfig()
    assert same[1] >= 2 * cfg.min_f_inliers, same
    assert other[1] < cfg.min_f_inliers, other


# --------------------------------------------------------------- pose graph
def _square(n=120, side=10.0):
    """Camera-to-world poses around a square (x forward along the path)."""
    per = np.linspace(0, 4, n, endpoint=False)
    seg, f = per.astype(int), per % 1
    c = np.array([[0, 0], [side, 0], [side, side], [0, side], [0, 0]], float)
    xy = c[seg] * (1 - f[:, None]) + c[seg + 1] * f[:, None]
    T = []
    for k in range(n):
        d = xy[(k + 1) % n] - xy[k]
        yaw = np.arctan2(d[1], d[0])
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        T.append(make_T(R, np.r_[xy[k], 0.0]))
    return np.stack(T)


def _drifted(T, yaw_per_step=0.01, scale_per_step=0.0):
    out = [T[0]]
    for k in range(1, len(T)):
        rel = inv_T(T[k - 1]) @ T[k]
        rel = make_T(rel[:3, :3] @ so3_exp(np.r_[0, 0, yaw_per_step]), rel[:3, 3] * (1 + scale_per_step) ** k)
        out.append(out[-1] @ rel)
    return np.stack(out)


def _ate(A, B):
    return float(np.sqrt(np.mean(np.sum((A[:, :3, 3] - B[:, :3, 3]) ** 2, 1))))


def _closing_loop(gt, k=0, scale_drift=0.0):
    """The true edge (n-1-k) -> k of a closed square, as the verifier reports
    it: translation in k's stream units, scale s_i / s_j of the drifted stream."""
    n = len(gt)
    i = n - 1 - k
    T = inv_T(gt[k]) @ gt[i]
    T[:3, 3] *= (1 + scale_drift) ** k
    return LoopEdge(i, k, i, k, T, 1.0, scale=(1 + scale_drift) ** (k - i))


def _unscaled(T):
    T = T.copy()
    T[:, :3, :3] /= np.cbrt(np.linalg.det(T[:, :3, :3]))[:, None, None]
    return T


def test_pose_graph_closes_a_drifted_square():
    gt = _square()
    raw = _drifted(gt, 0.004)
    step = float(np.median(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    for model in ("se3", "sim3"):
        corr, rep = optimise_pose_graph(raw, np.arange(len(gt)), [_closing_loop(gt)], LoopConfig(model=model), step)
        assert rep["error_after"] < rep["error_before"]
        assert _ate(_unscaled(corr), gt) < 0.35 * _ate(raw, gt), model
        assert np.allclose(corr[0], raw[0], atol=1e-6)  # the first keyframe is fixed


def test_sim3_graph_undoes_scale_drift_that_se3_cannot():
    gt = _square()
    raw = _drifted(gt, 0.004, scale_per_step=0.003)  # the stream's units grow 43% around the square
    step = float(np.median(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    loops = [_closing_loop(gt, k, 0.003) for k in (0, 1, 2)]
    ate = {}
    for model in ("se3", "sim3"):
        corr, _ = optimise_pose_graph(raw, np.arange(len(gt)), loops, LoopConfig(model=model), step)
        ate[model] = _ate(_unscaled(corr), gt)
    assert ate["sim3"] < 0.2 * _ate(raw, gt) and ate["sim3"] < 0.3 * ate["se3"], ate


def test_pose_graph_drops_a_loop_that_disagrees():
    gt = _square()
    raw = _drifted(gt, 0.004)
    n = len(gt)
    good = [LoopEdge(n - 1 - k, k, n - 1 - k, k, inv_T(gt[k]) @ gt[n - 1 - k], 1.0) for k in (0, 1, 2)]
    wrong = LoopEdge(60, 5, 60, 5, np.eye(4), 1.0)  # opposite corners claimed to coincide
    step = float(np.median(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    corr, rep = optimise_pose_graph(raw, np.arange(n), [*good, wrong], LoopConfig(), step)
    assert rep["loops_dropped"] == [3]
    assert _ate(corr, gt) < 0.35 * _ate(raw, gt)


# ----------------------------------------------------------------- frontend
def _result(n, T, rng, H=126, W=224):
    return FrameResult(
        index=n,
        timestamp=0.1 * n,
        T_world_cam=T,
        T_prev_cur=np.eye(4) if n else None,
        image=rng.random((H, W, 3), dtype=np.float32),
        descriptor=rng.standard_normal(16).astype(np.float32),
    )


def _push_moving(lc, n: int, seed: int) -> np.ndarray:
    """Push ``n`` frames of random images moving 0.1 forward each; -> the last pose."""
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    for k in range(n):
        T = T @ make_T(np.eye(3), np.r_[0, 0, 0.1])
        lc.push(_result(k, T.copy(), rng))
    return T


def test_push_never_waits_for_the_worker_and_trajectory_follows_corrections(monkeypatch):
    if not (DEFAULT / "manifest.json").is_file():
        pytest.skip("no default model package")
    gate = threading.Event()
    # every candidate passes the score and the pre-check, so the worker reaches the verification that hangs
    cfg = LoopConfig(kf_every=2, whiten_after=4, exclude_frames=4, seq_len=1, min_score=-1.0, min_f_inliers=0)
    lc = LoopClosure(DEFAULT, cfg)
    monkeypatch.setattr(lc, "try_loop", lambda *a, **k: gate.wait())  # a verification that hangs
    try:
        T = _push_moving(lc, 200, seed=0)
        assert lc.n_frames == 200  # every frame taken while the worker is stuck
        assert lc.stats["jobs_dropped"] > 0 and lc.stats["keyframes"] == 99
        t, traj = lc.trajectory()
        assert len(t) == 200 and np.allclose(traj[-1], T)  # no correction yet: the raw chain
        # a correction of the keyframes moves every frame, those after the last keyframe too
        shift = make_T(so3_exp(np.r_[0, 0.1, 0]), np.r_[1.0, 0, 0])
        with lc._lock:
            frames = np.asarray(lc._kf_frames)
        lc._corr = (np.einsum("ij,njk->nik", shift, lc._raw(frames[:50])), 50)
        _, traj2 = lc.trajectory()
        assert np.allclose(traj2[frames[10]], shift @ traj[frames[10]])
        assert np.allclose(traj2[-1], shift @ traj[-1])  # frames past keyframe 49 follow the newest correction
        assert np.allclose(traj2[:2], traj[:2])  # before the first keyframe: raw
    finally:
        gate.set()
        lc.close(drain=False)


def test_shutdown_stops_the_verification_in_hand_within_one_model_step():
    """close(drain=False) (Ctrl-C, SIGTERM): the pending queries are dropped
    and the verification in hand stops at its next model step, so what a
    shutdown waits for is bounded by one step, however many candidates and
    windows the query had left."""
    if not (DEFAULT / "manifest.json").is_file():
        pytest.skip("no default model package")
    import time

    from abot_edge.loop import LoopVerifier

    cfg = LoopConfig(kf_every=1, whiten_after=4, exclude_frames=4, seq_len=1, min_score=-1.0, min_f_inliers=0)
    lc = LoopClosure(DEFAULT, cfg)
    lc._verifier = LoopVerifier(DEFAULT, cfg, stop=lambda: lc._abort)
    started, steps = threading.Event(), {"n": 0, "after_abort": 0}
    step = lc._verifier.rec.step

    def slow_step(*a, **k):
        steps["n"] += 1
        steps["after_abort"] += lc._abort
        started.set()
        time.sleep(0.05)
        return step(*a, **k)

    lc._verifier.rec.step = slow_step
    try:
        _push_moving(lc, 40, seed=2)
        assert started.wait(60), lc.stats
    finally:
        lc.close(drain=False)
    # a verification is two windows of context + 1 steps; it stopped after at most one more
    assert steps["after_abort"] <= 1 and steps["n"] < 2 * (cfg.context + 1), steps
    assert lc.stats["jobs_stopped"] == 1 and lc.stats["accepted"] == 0 and lc.stats["worker_errors"] == 0
    assert not lc._worker.is_alive()


def test_keyframe_memory_stays_under_budget():
    if not (DEFAULT / "manifest.json").is_file():
        pytest.skip("no default model package")
    per_kf = 3 * 126 * 224 * 3  # context 2 + keyframe, uint8
    lc = LoopClosure(DEFAULT, LoopConfig(kf_every=1, budget_mb=40 * per_kf / 1e6, whiten_after=10**6))
    rng = np.random.default_rng(1)
    try:
        for n in range(300):
            lc.push(_result(n, np.eye(4), rng))
        s = lc.summary()
        assert s["keyframes"] == 298 and s["images_dropped"] > 200
        kept = sum(k.nbytes() for k in lc._kf.values())
        assert kept <= 40 * per_kf and kept == lc._kf_bytes
        assert lc._kf[297].images is not None  # the newest keyframes keep their images
    finally:
        lc.close(drain=False)


def test_push_needs_descriptor_and_image():
    if not (DEFAULT / "manifest.json").is_file():
        pytest.skip("no default model package")
    from abot_edge.errors import AbotEdgeError

    lc = LoopClosure(DEFAULT)
    try:
        with pytest.raises(AbotEdgeError, match="descriptors=True"):
            lc.push(FrameResult(index=0, timestamp=0.0, T_world_cam=np.eye(4)))
    finally:
        lc.close()


# --------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def noisy_loop_run():
    if not (DEFAULT / "manifest.json").is_file():
        pytest.skip("no default model package")
    from abot_eval.loop_eval import run_loop_sequence

    return run_loop_sequence(DEFAULT, "loop", None, 400, odometry="noisy", inject_wrong=True)


def test_loop_closure_cuts_drift_on_a_revisiting_sequence(noisy_loop_run):
    r = noisy_loop_run
    assert r["revisits"] > 50 and r["backend"]["accepted"] >= 1
    assert r["backend"]["jobs_dropped"] == 0  # each query done before the next frame: the same loops on any machine
    assert r["lc"]["ate_rmse"] <= 0.7 * r["raw"]["ate_rmse"], (r["raw"], r["lc"])
    # every accepted loop is a true revisit, by the criterion of _true_revisit: the place seen from at most
    # 5 m further along the path (the loop scene is ~25 m across; 294 <-> 48 is 4.0 m apart with its rotation
    # 2.5 deg off the truth, measured), the loop's rotation within 5 deg of the truth (a false pair is tens of
    # degrees off)
    assert all(e["true_distance_m"] < 5.0 and e["rot_err_deg"] < 5.0 for e in r["loops"]), r["loops"]


def test_an_injected_wrong_candidate_is_rejected(noisy_loop_run):
    w = noisy_loop_run["wrong_candidate"]
    assert w is not None and w["true_distance_m"] > 15 and not w["accepted"] and w["checks"]["reasons"]


def test_no_loop_on_a_sequence_that_never_revisits():
    if not (DEFAULT / "manifest.json").is_file():
        pytest.skip("no default model package")
    from abot_eval.loop_eval import run_loop_sequence

    r = run_loop_sequence(DEFAULT, "street", "drive", 300, seed=1_000_007, odometry="noisy")
    assert r["revisits"] == 0
    assert r["backend"]["accepted"] == 0 and r["lc"]["ate_rmse"] == pytest.approx(r["raw"]["ate_rmse"])


def _true_revisit(T_gt, i, j, T_j_i, max_dist=5.0, max_rot_err_deg=5.0):
    """Frames i and j within ``max_dist`` of each other in truth (the loop
    scene is ~25 m across; a frame may see the place from a few metres
    further along the same path), and the loop's rotation within
    ``max_rot_err_deg`` of the true relative rotation."""
    true = inv_T(T_gt[j]) @ T_gt[i]
    dist = float(np.linalg.norm(T_gt[i][:3, 3] - T_gt[j][:3, 3]))
    return dist < max_dist and rot_deg(np.asarray(T_j_i)[:3, :3].T @ true[:3, :3]) < max_rot_err_deg


def _run_with_loops(tmp_path, src, *extra):
    import json

    from abot_cli import main

    out = tmp_path / "run"
    argv = ["run", src, "--model", str(DEFAULT), "--out", str(out), "--loop-closure", "--threads", "2", *extra]
    assert main(argv) == 0
    return out, json.loads((out / "summary.json").read_text()), json.loads((out / "loops.json").read_text())


def test_run_loop_closure_cli_writes_corrected_outputs(tmp_path):
    """The README's example at the loop scene's default length (300 frames:
    the second pass starts at frame ~264), with the model's own focal
    (``--focal model``: an odometry that drifts 2.3 m, for the loops to
    correct; at the simulated camera's focal it drifts 0.49 m and the loops
    leave it at 0.50, measured): loops found, every one a true revisit, the
    loop-closed ATE at least 30% lower."""
    if not (DEFAULT / "manifest.json").is_file():
        pytest.skip("no default model package")
    from abot_edge.trajectory import read_tum

    out, s, info = _run_with_loops(tmp_path, "sim:loop", "--focal", "model")
    lc = s["loop_closure"]
    assert lc["keyframes"] > 50 and lc["accepted"] >= 1 and lc["worker_errors"] == 0
    t_raw, T_raw = read_tum(out / "trajectory_tum.txt")
    t_lc, T_lc = read_tum(out / "trajectory_lc_tum.txt")
    np.testing.assert_array_equal(t_raw, t_lc)
    assert len(np.loadtxt(out / "trajectory_lc_kitti.txt")) == len(t_raw) == 300
    assert len(info["loops"]) == lc["accepted"] and all(not e["checks"]["reasons"] for e in info["loops"])
    _, T_gt = read_tum(out / "groundtruth_tum.txt")
    for e in info["loops"]:
        assert _true_revisit(T_gt, e["frame_i"], e["frame_j"], e["T_j_i"]), e
    # every query is logged with what became of each candidate
    assert len(info["queries"]) == lc["queries"]
    results = [c["result"] for q in info["queries"] for c in q["candidates"]]
    assert results.count("accepted") == lc["accepted"]
    assert (out / "map_lc.ply").read_bytes().startswith(b"ply\n")
    ev = s["eval"]
    assert ev["model_loop_closed"]["ate_rmse"] <= 0.7 * ev["model"]["ate_rmse"], ev


def test_loop_closure_on_real_footage_that_revisits(tmp_path, shared_dir):
    """7-Scenes (real, handheld): the frames 150-700 excerpt passes twice by
    two places (frames ~490-560 see again what ~290-340 saw, ~600-680 what
    ~160-210 saw): loops found, every one true against the ground truth, the
    loop-closed ATE lower."""
    scenes = shared_dir / "data" / "real" / "sevenscenes"
    if not scenes.is_dir():
        pytest.skip(f"{scenes} not here (the real excerpts sit beside the repository, in ../shared)")
    if not (DEFAULT / "manifest.json").is_file():
        pytest.skip("no default model package")
    from abot_edge.trajectory import read_tum

    # the model's own focal (--focal model): at the layout's focal the odometry is 0.178 m there and the
    # loops leave it at 0.175 (measured): too little left to correct for a bar
    out, s, info = _run_with_loops(tmp_path, f"{scenes}@150:700", "--focal", "model")
    _, T_gt = read_tum(out / "groundtruth_tum.txt")
    assert s["loop_closure"]["accepted"] >= 1
    for e in info["loops"]:
        # frame indices in the run are those of the excerpt
        # (accepted loops on the whole recording: 0.19-0.37 m apart, rotation 1.1-6.6 deg off the truth;
        # false pairs are 12-84 deg off: measured)
        assert _true_revisit(T_gt, e["frame_i"], e["frame_j"], e["T_j_i"], max_dist=0.5, max_rot_err_deg=8.0), e
    ev = s["eval"]
    # measured: 0.194 -> 0.124-0.175 m over four runs (the worker's timing varies; the window depth's
    # odometry leaves the loops less to correct than the 0.430 -> 0.174 of --track-window 0)
    assert ev["model_loop_closed"]["ate_rmse"] < 0.95 * ev["model"]["ate_rmse"], ev
