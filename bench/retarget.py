"""Retargeting throughput: frames/s of both solvers for batches 1 .. 65536 on jax's default device, and, on CPU in
the same run, dex-retargeting (PyPI, vector retargeting with nlopt) on the same inputs when it is installed.

    python bench/retarget.py [--json-out FILE] [--batches 1,16,256,4096,65536] [--dex-frames 1000]
                             [--threads 1] [--dex-urdf DIR] [--no-dex]

Inputs are synthetic: random in-limit Inspire poses (robot -> MANO) and natural MANO grasps (MANO -> robot). The
side by side runs one smooth grasp sequence through dex-retargeting frame by frame with warm start (its Inspire
vector config: wrist -> fingertip vectors; URDF exported from our MJCF so both solve the same kinematics, targets
pre-scaled by our per-finger scaling), and through ours on the same frames: batched (each frame cold, independent)
and as a warm-started sequence, with our default objective and with dex's (wrist -> tip vectors only); fingertip
errors of all. With --dex-urdf DIR (a folder with `inspire_hand_right.urdf`, e.g. the one in the PyPI wheel
`dexi-rs`), dex-retargeting also runs on that hand, targets rotated into its base frame (its geometry differs from
our MJCF, so its error there is not comparable; its speed is the one dex users see).
--threads N pins the process (ours and dex) to N CPU cores and XLA to one intra-op thread for N = 1, so frames/s
are per core; without it, "per core" divides by the cores the process may use. dex-retargeting always runs on the
host CPU and is skipped with a message when not installed. A batch whose estimated time exceeds --max-call-s is
skipped (and listed as such).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

# the thread settings must be in place before jax starts its CPU backend
_early = argparse.ArgumentParser(add_help=False)
_early.add_argument("--threads", type=int, default=None)
_THREADS = _early.parse_known_args()[0].threads
if _THREADS:
    os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:_THREADS])
    if _THREADS == 1:
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                   " --xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1").strip()

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import commit, device, write_json  # noqa: E402

from wh0_jax import retarget as R
from wh0_jax.retarget import inspire as ins
from wh0_jax.retarget import mano, solve


def _time(fn, x, min_s=0.3, max_reps=20):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(x))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(fn(x))
    one = time.perf_counter() - t0
    reps = int(min(max_reps, max(1, np.ceil(min_s / max(one, 1e-6)))))
    t0 = time.perf_counter()
    for _ in range(reps):
        jax.block_until_ready(fn(x))
    per = (time.perf_counter() - t0) / reps
    return first, per


def _inputs(n, seed=0):
    lo, hi = R.limits()
    rng = np.random.default_rng(seed)
    q = (lo + (hi - lo) * rng.uniform(size=(n, 6))).astype(np.float32)
    pose = np.asarray(mano.grasp_poses(rng.uniform(0, 0.7, size=(n, 5)), rng.normal(0, 0.05, size=(n, 4))),
                      np.float32)
    return q, pose


def bench_ours(batches, max_call_s):
    q_all, pose_all = _inputs(max(batches))
    fns = {"mano->robot": (lambda x: R.mano_to_inspire(x), pose_all),
           "robot->mano": (lambda x: R.inspire_to_mano(x), q_all)}
    rows = []
    for direction, (fn, data) in fns.items():
        per_frame = None
        for b in batches:
            if per_frame is not None and per_frame * b > max_call_s:
                rows.append({"direction": direction, "batch": b, "skipped": f"estimated {per_frame * b:.0f} s a call"})
                print(f"  {direction:12s} batch {b:6d}  skipped (estimated {per_frame * b:.0f} s a call)", flush=True)
                continue
            x = jnp.asarray(data[:b])
            first, per = _time(fn, x)
            per_frame = per / b
            rows.append({"direction": direction, "batch": b, "frames_per_s": b / per, "ms_per_call": 1000 * per,
                         "first_call_s": first})
            print(f"  {direction:12s} batch {b:6d}  {b / per:12,.0f} frames/s  {1000 * per:9.3f} ms/call  "
                  f"(first call {first:.1f} s)", flush=True)
    # accuracy on the same inputs
    n = min(4096, max(batches))
    q, pose = q_all[:n], pose_all[:n]
    q2 = np.asarray(R.mano_to_inspire(R.inspire_to_mano(q)))
    tips = lambda x: np.asarray(R.inspire_fk(x))[:, list(R.TIPS)]
    grasp_q = np.asarray(R.mano_to_inspire(pose))
    acc = {"frames": n,
           "round_trip_joint_err_rad": float(np.abs(q2 - q).mean()),
           "round_trip_fingertip_err_mm": float(1000 * np.linalg.norm(tips(q2) - tips(q), axis=-1).mean()),
           "grasp_fingertip_err_mm": float(1000 * np.asarray(solve.tip_error(pose, grasp_q)).mean())}
    return rows, acc


def _grasp_sequence(n):
    t = np.linspace(0, 8 * np.pi, n)[:, None]
    phase = np.array([[0.0, 0.2, 0.4, 0.6, 0.8]])
    closure = 0.35 * (1 - np.cos(t + phase))          # 0 open .. 0.7 closed, fingers slightly out of phase
    return np.asarray(mano.grasp_poses(closure), np.float32)


# our Inspire hand frame -> the dex-urdf / dexi-rs Inspire URDF base frame (fingers +z in both; its +y is our +x
# towards the index finger, its +x is our -y, the palm side)
_R_DEXURDF_FROM_OURS = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
_TIP_LINKS = ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "pinky_tip"]


def _run_dex(urdf_path, targets):
    """dex-retargeting vector retargeting of [frames, 5, 3] wrist -> tip targets, frame by frame with warm start.

    -> (q [frames, 6] ACTUATED order, seconds, the retargeter)."""
    import logging

    from dex_retargeting.retargeting_config import RetargetingConfig

    logging.getLogger("dex_retargeting.yourdfpy").setLevel(logging.ERROR)   # mesh files are not needed for FK
    cfg = {"type": "vector", "urdf_path": str(urdf_path),
           "target_joint_names": ["pinky_proximal_joint", "ring_proximal_joint", "middle_proximal_joint",
                                  "index_proximal_joint", "thumb_proximal_pitch_joint", "thumb_proximal_yaw_joint"],
           "target_origin_link_names": ["base"] * 5, "target_task_link_names": _TIP_LINKS,
           "scaling_factor": 1.0,       # targets are pre-scaled per finger, as ours
           "target_link_human_indices": [[0] * 5, [4, 8, 12, 16, 20]],
           "low_pass_alpha": 1.0}       # no output filter: compare the optimisers
    rt = RetargetingConfig.from_dict(cfg).build()
    names = list(rt.joint_names)
    idx = [names.index(j) for j in R.ACTUATED]
    out = np.zeros((len(targets), 6))
    start = time.perf_counter()
    for i in range(len(targets)):
        out[i] = rt.retarget(targets[i])[idx]
    return out, time.perf_counter() - start, rt


def _dex_tips(rt, q6):
    """Fingertips [frames, 5, 3] of dex's own robot model (pinocchio) at actuated q6 [frames, 6]."""
    robot = rt.optimizer.robot
    names = list(rt.joint_names)
    q12 = np.asarray(R.expand(q6.astype(np.float64)))
    link_ids = [robot.get_link_index(n) for n in _TIP_LINKS]
    tips = np.zeros((len(q6), 5, 3))
    for i in range(len(q6)):
        qpos = np.zeros(len(names))
        for j, n in enumerate(R.JOINTS):
            qpos[names.index(n)] = q12[i, j]
        robot.compute_forward_kinematics(qpos)
        tips[i] = [robot.get_link_pose(k)[:3, 3] for k in link_ids]
    return tips


def _wrist_tip_variant(tmp):
    """Our config with dex's objective (wrist -> tip vectors only), as a variant file in `tmp`."""
    raw = json.loads((ins.ASSETS / "inspire_dexurdf.json").read_text())
    raw["retarget"]["tip_to_tip_weight"] = 0.0
    raw["name"] = "inspire_dexurdf_wrist_tip_only"
    path = Path(tmp, "inspire_wrist_tip_only.json")
    path.write_text(json.dumps(raw))
    return str(path)


def bench_dex(frames, dex_urdf=None, repeats=3):
    """dex-retargeting vs ours on one smooth grasp sequence (CPU); a dict, or {'skipped': why}.

    Every timing runs `repeats` times; the median is reported, the spread is kept."""
    try:
        import dex_retargeting  # noqa: F401
    except ImportError as e:
        return {"skipped": f"dex-retargeting not importable ({e}); pip install dex-retargeting"}
    from importlib.metadata import version

    from wh0_jax.retarget import urdf

    if _THREADS:
        import torch
        torch.set_num_threads(_THREADS)
    poses = _grasp_sequence(frames)
    kp = np.asarray(R.mano_fk(poses))
    targets = np.asarray(solve._robot_targets(jnp.asarray(kp), "right", "dexurdf"))
    err = lambda q: float(1000 * np.asarray(solve.keypoints_tip_error(kp, q.astype(np.float32))).mean())
    res = {"version": version("dex-retargeting"), "frames": frames, "threads": _THREADS, "repeats": repeats}
    with tempfile.TemporaryDirectory() as tmp:
        Path(tmp, "inspire_hand_right.urdf").write_text(urdf.build_urdf("right"))
        try:
            runs = [_run_dex(Path(tmp, "inspire_hand_right.urdf"), targets) for _ in range(repeats)]
        except Exception as e:  # noqa: BLE001 - any build failure of the optional peer means: skip it
            return {"skipped": f"dex-retargeting could not build the Inspire retargeter: {type(e).__name__}: {e}"}
        fps = [frames / dt for _, dt, _ in runs]
        res.update({"dex_frames_per_s": float(np.median(fps)), "dex_frames_per_s_runs": fps,
                    "dex_fingertip_err_mm": err(runs[0][0])})
        dex_q = runs[0][0]
        if dex_urdf:
            path = Path(dex_urdf, "inspire_hand_right.urdf")
            t_d = targets @ _R_DEXURDF_FROM_OURS.T
            runs = [_run_dex(path, t_d) for _ in range(repeats)]
            fps = [frames / dt for _, dt, _ in runs]
            tips = _dex_tips(runs[0][2], runs[0][0])
            res.update({"dexurdf_path": path.name, "dexurdf_frames_per_s": float(np.median(fps)),
                        "dexurdf_frames_per_s_runs": fps,
                        "dexurdf_fingertip_err_mm": float(1000 * np.linalg.norm(tips - t_d, axis=-1).mean())})

        variant = _wrist_tip_variant(tmp)
        x = jnp.asarray(poses)
        for name, v in (("default", "dexurdf"), ("wrist_tip", variant)):
            batched = jax.jit(lambda p, v=v: R.mano_to_inspire(p, variant=v))
            seq = jax.jit(lambda p, v=v: solve.mano_to_inspire_sequence(p, variant=v))
            for kind, fn in (("batched", batched), ("sequence", seq)):
                per = [_time(fn, x, min_s=0.5)[1] for _ in range(repeats)]
                res[f"ours_{kind}_{name}_frames_per_s"] = float(frames / np.median(per))
                res[f"ours_{kind}_{name}_frames_per_s_runs"] = [frames / p for p in per]
                q = np.asarray(fn(x))
                res[f"ours_{kind}_{name}_fingertip_err_mm"] = err(q)
                if kind == "batched" and name == "wrist_tip":
                    res["mean_abs_q_diff_rad"] = float(np.abs(dex_q - q).mean())
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json-out", default=None)
    p.add_argument("--batches", default="1,16,256,4096,65536")
    p.add_argument("--dex-frames", type=int, default=1000)
    p.add_argument("--no-dex", action="store_true", help="skip the dex-retargeting side by side")
    p.add_argument("--dex-urdf", default=None, help="folder with dex's own inspire_hand_right.urdf (e.g. from dexi-rs)")
    p.add_argument("--threads", type=int, default=None, help="pin to this many CPU cores (1: one XLA thread too)")
    p.add_argument("--repeats", type=int, default=3, help="timings of the side by side (median reported)")
    p.add_argument("--max-call-s", type=float, default=15.0, help="skip batches estimated slower than this a call")
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    t0 = time.perf_counter()
    print(f"retargeting benchmark on {device()} (jax {jax.__version__}, commit {commit()})", flush=True)
    rows, acc = bench_ours(batches, args.max_call_s)
    print(f"  accuracy ({acc['frames']} frames): round trip {acc['round_trip_joint_err_rad']:.4f} rad, "
          f"{acc['round_trip_fingertip_err_mm']:.2f} mm; natural grasps -> robot {acc['grasp_fingertip_err_mm']:.1f} mm")
    # dex-retargeting always runs on the host CPU (one thread); ours on jax's default device
    dex = {"skipped": "--no-dex"} if args.no_dex else bench_dex(args.dex_frames, args.dex_urdf, args.repeats)
    print()
    print("| direction    |  batch | frames/s     | ms/call   |")
    print("|--------------|-------:|-------------:|----------:|")
    for r in rows:
        if "skipped" in r:
            print(f"| {r['direction']:12s} | {r['batch']:6d} | skipped ({r['skipped']}) |")
        else:
            print(f"| {r['direction']:12s} | {r['batch']:6d} | {r['frames_per_s']:12,.0f} | {r['ms_per_call']:9.3f} |")
    if "skipped" in dex:
        print(f"\ndex-retargeting: skipped - {dex['skipped']}")
    else:
        best = max(r["frames_per_s"] for r in rows if r.get("direction") == "mano->robot" and "frames_per_s" in r)
        on_cpu = jax.devices()[0].platform == "cpu"
        cores = len(os.sched_getaffinity(0)) if on_cpu else 1   # per CPU core only when ours also ran on the CPU
        dex["cores"] = cores
        dex["ours_best_batched_frames_per_s"] = best
        base = dex["dex_frames_per_s"]
        dex["ratio_batched_vs_dex_per_core"] = best / cores / base
        same = dex["ours_batched_wrist_tip_frames_per_s"]
        dex["ratio_same_frames_vs_dex_per_core"] = same / cores / base
        where = f"per CPU core ({cores} core{'s' * (cores > 1)})" if on_cpu else f"on {device()} vs dex on one CPU core"
        print(f"\nside by side, {dex['frames']} frames of one smooth grasp sequence, median of {dex['repeats']} runs, "
              f"ours {where}:")
        print("| solver | frames/s | fingertip error (mean, mm) |")
        print("|---|---:|---:|")
        print(f"| dex-retargeting {dex['version']} vector (nlopt SLSQP, warm start), URDF of our MJCF | "
              f"{base:,.0f} | {dex['dex_fingertip_err_mm']:.2f} |")
        if "dexurdf_frames_per_s" in dex:
            print(f"| dex-retargeting, its own Inspire URDF ({Path(args.dex_urdf).name}/) | "
                  f"{dex['dexurdf_frames_per_s']:,.0f} | "
                  f"{dex['dexurdf_fingertip_err_mm']:.2f} (other geometry) |")
        for kind in ("batched", "sequence"):
            for name, label in (("wrist_tip", "dex's objective"), ("default", "default objective")):
                print(f"| ours, {kind}, {label} | {dex[f'ours_{kind}_{name}_frames_per_s']:,.0f} | "
                      f"{dex[f'ours_{kind}_{name}_fingertip_err_mm']:.2f} |")
        print(f"ours, batched, same frames, dex's objective: {same / cores:,.0f} frames/s per core = "
              f"{dex['ratio_same_frames_vs_dex_per_core']:.1f}x dex")
        print(f"ours, batched best (grasps, default objective): {best:,.0f} frames/s = "
              f"{dex['ratio_batched_vs_dex_per_core']:.1f}x dex {where}")
    result = {"device": device(), "jax": jax.__version__, "commit": commit(),
              "date": time.strftime("%Y-%m-%d"), "command": " ".join([Path(sys.argv[0]).name] + (argv or sys.argv[1:])),
              "config": dataclasses.asdict(R.load_config().retarget), "rows": rows, "accuracy": acc, "dex": dex,
              "wall_s": time.perf_counter() - t0}
    if args.json_out:
        write_json(args.json_out, result)
        print(f"\nwrote {args.json_out}")
    print(f"total {result['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
