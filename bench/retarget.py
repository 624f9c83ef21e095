"""Retargeting throughput: frames/s of both solvers for batches 1 .. 65536 on jax's default device, and, on CPU in
the same run, dex-retargeting (PyPI, vector retargeting with nlopt) on the same inputs when it is installed.

    python bench/retarget.py [--json-out FILE] [--batches 1,16,256,4096,65536] [--dex-frames 1000]

Inputs are synthetic: random in-limit Inspire poses (robot -> MANO) and natural MANO grasps (MANO -> robot). The
side by side runs a smooth grasp sequence frame by frame with warm start through dex-retargeting (its Inspire
vector config: wrist -> fingertip vectors; URDF exported from our MJCF so both solve the same kinematics, targets
pre-scaled by our per-finger scaling) and through our sequence solver, and reports both fingertip errors.
dex-retargeting always runs on the host CPU (one thread) and is skipped with a message when not installed. A batch
whose estimated time exceeds --max-call-s is skipped (and listed as such).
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

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import commit, device  # noqa: E402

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


def bench_dex(frames):
    """dex-retargeting vs our sequence solver on one smooth grasp sequence (CPU); a dict, or {'skipped': why}."""
    try:
        from dex_retargeting.retargeting_config import RetargetingConfig
    except ImportError as e:
        return {"skipped": f"dex-retargeting not importable ({e}); pip install dex-retargeting"}
    from wh0_jax.retarget import urdf

    poses = _grasp_sequence(frames)
    kp = np.asarray(R.mano_fk(poses))
    targets = np.asarray(jax.vmap(lambda k: solve._robot_targets(k, "right", "dexurdf"))(jnp.asarray(kp)))
    with tempfile.TemporaryDirectory() as tmp:
        Path(tmp, "inspire_hand_right.urdf").write_text(urdf.build_urdf("right"))
        cfg = {"type": "vector", "urdf_path": str(Path(tmp, "inspire_hand_right.urdf")),
               "target_joint_names": ["pinky_proximal_joint", "ring_proximal_joint", "middle_proximal_joint",
                                      "index_proximal_joint", "thumb_proximal_pitch_joint",
                                      "thumb_proximal_yaw_joint"],
               "target_origin_link_names": ["base"] * 5,
               "target_task_link_names": ["thumb_tip", "index_tip", "middle_tip", "ring_tip", "pinky_tip"],
               "scaling_factor": 1.0,       # targets are pre-scaled per finger, as ours
               "target_link_human_indices": [[0] * 5, [4, 8, 12, 16, 20]],
               "low_pass_alpha": 1.0}       # no output filter: compare the optimisers
        try:
            rt = RetargetingConfig.from_dict(cfg).build()
        except Exception as e:  # noqa: BLE001 - any build failure of the optional peer means: skip it
            return {"skipped": f"dex-retargeting could not build the Inspire retargeter: {type(e).__name__}: {e}"}
        names = list(rt.joint_names)
        idx = [names.index(j) for j in R.ACTUATED]
        out = np.zeros((frames, 6))
        start = time.perf_counter()
        for i in range(frames):
            out[i] = rt.retarget(targets[i])[idx]
        dt = time.perf_counter() - start
    dex_err = float(1000 * np.asarray(solve.keypoints_tip_error(kp, out.astype(np.float32))).mean())

    seq = jax.jit(lambda p: solve.mano_to_inspire_sequence(p))
    first, per = _time(seq, jnp.asarray(poses), min_s=0.5)
    ours_q = np.asarray(seq(jnp.asarray(poses)))
    ours_err = float(1000 * np.asarray(solve.keypoints_tip_error(kp, ours_q)).mean())
    # the same objective as dex's config: wrist -> tip vectors only
    with tempfile.TemporaryDirectory() as tmp:
        raw = json.loads((ins.ASSETS / "inspire_dexurdf.json").read_text())
        raw["retarget"]["tip_to_tip_weight"] = 0.0
        raw["name"] = "inspire_dexurdf_wrist_tip_only"
        path = Path(tmp, "inspire_wrist_tip_only.json")
        path.write_text(json.dumps(raw))
        variant = str(path)
        q_wt = np.asarray(solve.mano_to_inspire_sequence(jnp.asarray(poses), variant=variant))
        wt_err = float(1000 * np.asarray(solve.keypoints_tip_error(kp, q_wt)).mean())
    from importlib.metadata import version
    return {"version": version("dex-retargeting"), "frames": frames,
            "dex_frames_per_s": frames / dt, "dex_ms_per_frame": 1000 * dt / frames, "dex_threads": 1,
            "dex_fingertip_err_mm": dex_err,
            "ours_sequence_frames_per_s": frames / per, "ours_sequence_fingertip_err_mm": ours_err,
            "ours_sequence_wrist_tip_only_fingertip_err_mm": wt_err,
            "mean_abs_q_diff_rad": float(np.abs(out - ours_q).mean())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json-out", default=None)
    p.add_argument("--batches", default="1,16,256,4096,65536")
    p.add_argument("--dex-frames", type=int, default=1000)
    p.add_argument("--no-dex", action="store_true", help="skip the dex-retargeting side by side")
    p.add_argument("--max-call-s", type=float, default=15.0, help="skip batches estimated slower than this a call")
    args = p.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",")]
    t0 = time.perf_counter()
    print(f"retargeting benchmark on {device()} (jax {jax.__version__}, commit {commit()})", flush=True)
    rows, acc = bench_ours(batches, args.max_call_s)
    print(f"  accuracy ({acc['frames']} frames): round trip {acc['round_trip_joint_err_rad']:.4f} rad, "
          f"{acc['round_trip_fingertip_err_mm']:.2f} mm; natural grasps -> robot {acc['grasp_fingertip_err_mm']:.1f} mm")
    # dex-retargeting always runs on the host CPU (one thread); ours on jax's default device
    dex = {"skipped": "--no-dex"} if args.no_dex else bench_dex(args.dex_frames)
    print()
    print(f"| direction    |  batch | frames/s     | ms/call   |")
    print(f"|--------------|-------:|-------------:|----------:|")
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
        cores = (os.cpu_count() or 1) if on_cpu else 1    # per CPU core only when ours also ran on the CPU
        dex["ours_best_batched_frames_per_s"] = best
        dex["ratio_batched_vs_dex_per_core"] = best / cores / dex["dex_frames_per_s"]
        print(f"\ndex-retargeting {dex['version']} (1 thread, {dex['frames']} frames, warm start): "
              f"{dex['dex_frames_per_s']:,.0f} frames/s, fingertip error {dex['dex_fingertip_err_mm']:.2f} mm")
        print(f"ours, sequence (warm start, scan): {dex['ours_sequence_frames_per_s']:,.0f} frames/s, "
              f"fingertip error {dex['ours_sequence_fingertip_err_mm']:.2f} mm "
              f"(wrist->tip only objective: {dex['ours_sequence_wrist_tip_only_fingertip_err_mm']:.2f} mm)")
        where = f"per CPU core ({cores} cores)" if on_cpu else f"on {device()} vs dex on one CPU core"
        print(f"ours, batched best: {best:,.0f} frames/s = {dex['ratio_batched_vs_dex_per_core']:.1f}x dex {where}")
    result = {"device": device(), "jax": jax.__version__, "commit": commit(),
              "date": time.strftime("%Y-%m-%d"), "command": " ".join([Path(sys.argv[0]).name] + (argv or sys.argv[1:])),
              "config": dataclasses.asdict(R.load_config().retarget), "rows": rows, "accuracy": acc, "dex": dex,
              "wall_s": time.perf_counter() - t0}
    if args.json_out:
        Path(args.json_out).write_text(json.dumps(result, indent=1))
        print(f"\nwrote {args.json_out}")
    print(f"total {result['wall_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
