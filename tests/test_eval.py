"""Evaluation: key frames and targets on synthetic trajectories, wrist integration against the data pipeline's
action maths, the blanked-instruction loader option, and `wh0 eval` end to end on a tiny run."""
from __future__ import annotations

import json
import os

import cv2
import jax
import numpy as np
import pytest

from wh0_jax import configs, metrics, policy
from wh0_jax.data.geometry import euler_from_matrix, matrix_from_euler
from wh0_jax.types import CHUNK

RNG = np.random.default_rng(0)


def _reach(target, start, frames=40, reach=26, place=None, noise=0.0, rng=RNG):
    """A minimum-jerk reach from start to target that closes the hand on arrival (and, with `place`, carries the
    object there and opens): wrist [T,3] metres and joint Euler angles [T,45]."""
    t = np.arange(frames, dtype=np.float64)
    def mj(a, b, t0, t1):
        tau = np.clip((t - t0) / (t1 - t0), 0, 1)
        s = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5
        return a + (b - a) * s[:, None]
    pos = mj(np.asarray(start), np.asarray(target), 0, reach)
    grip = np.clip((t - reach + 4) / 6, 0, 1)
    if place is not None:
        later = mj(np.asarray(target), np.asarray(place), reach + 4, frames - 6)
        pos = np.where(t[:, None] > reach + 4, later, pos)
        grip = np.where(t > frames - 6, np.clip(1 - (t - frames + 6) / 3, 0, 1), grip)
    pos = pos + rng.normal(0, noise, pos.shape) * (t < reach)[:, None]
    joints = np.zeros((frames, 15, 3))
    joints[..., 0] = 0.1 + 1.0 * grip[:, None] + rng.normal(0, 0.01, (frames, 15))
    return pos, joints.reshape(frames, 45)


def _estimate(pos, joints, **kw):
    return metrics.estimate_target(pos, metrics.speed_from_positions(pos), metrics.grasp_closure(joints), **kw)


@pytest.mark.parametrize("seed", range(5))
def test_target_of_a_synthetic_reach_is_the_grasp_position(seed):
    rng = np.random.default_rng(seed)
    target = rng.uniform([-0.2, -0.1, 0.3], [0.2, 0.1, 0.6])
    start = target + rng.uniform(-0.25, 0.25, 3)
    pos, joints = _reach(target, start, noise=0.002, rng=rng)
    xyz, key = _estimate(pos, joints)
    assert key.kind == metrics.GRASP and abs(key.frame - 26) <= 2, key
    assert metrics.distance_cm(xyz, target) < 0.5


def test_pick_and_place_target_is_the_grasp_not_the_release():
    target, place = np.array([0.1, 0.0, 0.5]), np.array([-0.15, 0.05, 0.45])
    pos, joints = _reach(target, [0.0, 0.2, 0.3], frames=60, reach=20, place=place)
    keys = metrics.key_frames(metrics.speed_from_positions(pos), metrics.grasp_closure(joints))
    assert [k.kind for k in keys] == [metrics.GRASP, metrics.RELEASE]
    assert metrics.distance_cm(pos[keys[1].frame], place) < 0.5  # the release is at the placement
    xyz, key = _estimate(pos, joints)
    assert key == keys[0] and metrics.distance_cm(xyz, target) < 0.5
    # Fingertips [T, k, 3]: their mean at the key frame.
    tips = pos[:, None, :] + np.array([[0.0, 0.0, 0.02], [0.0, 0.0, -0.02]])
    xyz2, _ = _estimate(tips, joints)
    np.testing.assert_allclose(xyz2, xyz, atol=1e-12)


def test_no_grasp_change_or_no_slow_down_has_no_key_frame():
    pos, joints = _reach([0.1, 0, 0.5], [0, 0.2, 0.3])
    flat = np.full_like(joints, 0.1)
    with pytest.raises(ValueError, match="no key interaction frame"):
        _estimate(pos, flat)
    # The hand closes while moving at constant speed: no speed minimum near the change.
    line = np.linspace([0, 0, 0.3], [0.4, 0, 0.3], 40)
    assert metrics.key_frames(metrics.speed_from_positions(line) + np.arange(40) * 1e-4,
                              metrics.grasp_closure(joints), window=3) == []


def test_matrix_from_euler_matches_the_data_pipeline():
    e = RNG.uniform(-np.pi, np.pi, (20, 3)) * [1, 0.5, 1]
    np.testing.assert_allclose(metrics.matrix_from_euler(e), matrix_from_euler(e), atol=1e-12)
    np.testing.assert_allclose(metrics.rotation_angle(matrix_from_euler([[0.3, 0, 0]])), [0.3], atol=1e-12)


def _random_rot(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(n, 3, 3)


def test_integrating_the_data_pipeline_actions_recovers_the_wrist_poses_with_a_moving_camera():
    from wh0_jax.data.episode import make_sample, new_episode

    rng = np.random.default_rng(3)
    n = 24
    transl = np.cumsum(rng.normal(0, 0.02, (n, 3)), 0)
    rot = _random_rot(rng, 1) @ matrix_from_euler(np.cumsum(rng.normal(0, 0.15, (n, 3)), 0))
    ext = np.repeat(np.eye(4)[None], n, 0)
    ext[:, :3, :3] = _random_rot(rng, n)  # a different camera pose every frame
    ext[:, :3, 3] = rng.normal(0, 0.5, (n, 3))
    pose = np.broadcast_to(np.eye(3), (n, 15, 3, 3))
    hands = {"right": {"rot": rot, "transl": transl, "pose": pose, "kept": np.ones(n, bool), "betas": np.zeros(10)}}
    ep = new_episode("moving", "wmh", "x", np.eye(3), (8, 8), hands, extrinsics=ext)
    for t in (0, 5, n - CHUNK - 1):
        s = make_sample(ep, t)
        r = slice(51, 102)
        pos, rots = metrics.integrate_wrist(s["state"][r][:3], s["state"][r][3:6], s["actions"][:, r][:, :3],
                                            s["actions"][:, r][:, 3:6], s["action_mask"][:, 51])
        a = t + np.arange(CHUNK + 1)
        want_p = transl[a] @ ext[t, :3, :3].T + ext[t, :3, 3]
        want_r = ext[t, :3, :3] @ rot[a]
        np.testing.assert_allclose(pos, want_p, atol=1e-5)  # float32 actions
        np.testing.assert_allclose(rots, want_r, atol=1e-4)
        # A point on the hand, moved from the camera frame of t + 8 to that of t by the wrist's pose in both.
        k = t + 8
        p_k = transl[k] @ ext[k, :3, :3].T + ext[k, :3, 3]
        r_k = ext[k, :3, :3] @ rot[k]
        tip_world = transl[k] + rot[k] @ np.array([0.09, 0.01, 0.0])
        tip_k = ext[k, :3, :3] @ tip_world + ext[k, :3, 3]
        got = metrics.transfer_point(tip_k, (p_k, r_k), (pos[8], rots[8]))
        np.testing.assert_allclose(got, ext[t, :3, :3] @ tip_world + ext[t, :3, 3], atol=1e-4)
    # Masked steps hold the pose.
    pos, _ = metrics.integrate_wrist(np.zeros(3), np.zeros(3), np.ones((4, 3)), np.zeros((4, 3)), [1, 0, 1, 0])
    np.testing.assert_allclose(pos[:, 0], [0, 1, 1, 2, 2])
    assert euler_from_matrix(np.eye(3)).shape == (3,)


def test_summaries():
    s = metrics.summarize([1.0, 3.0])
    assert s == {"mean": 2.0, "std": 1.0, "median": 2.0, "n": 2}
    assert metrics.summarize([])["n"] == 0
    assert metrics.masked_mse([1.0, 5.0], [0.0, 0.0], [1, 0]) == 1.0


# --------------------------------------------------------------------------------------------------------------
# Data option and CLI on a tiny run
# --------------------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from wh0_jax.data import build_demo

    d = str(tmp_path_factory.mktemp("evaldata"))
    return build_demo(d, image_size=56, counts={"train": {"wmh": 2, "teleop": 1}, "eval": {"wmh": 3, "teleop": 2}})


def test_blank_instruction_gives_empty_prompts(tiny_data):
    from wh0_jax.data import make_loader

    cfg = configs.override(configs.get("tiny"), {"data.data_dir": tiny_data, "data.prompt_len": 12})
    full = next(make_loader(cfg, split="train"))
    blank = next(make_loader(configs.override(cfg, {"data.blank_instruction": True}), split="train"))
    assert full["token_mask"].sum(1).min() > 2
    assert (blank["token_mask"].sum(1) == 1).all()  # <bos> only
    for k in ("image", "actions", "state"):
        np.testing.assert_array_equal(full[k], blank[k])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_data):
    """A run directory with untrained tiny params (config, stats, params export) without training."""
    from wh0_jax.data import load_stats_for
    from wh0_jax.data.stats import write_stats
    from wh0_jax.train import checkpoint as ckpt

    out = str(tmp_path_factory.mktemp("tinyrun"))
    cfg = configs.override(configs.get("tiny"), {"data.data_dir": tiny_data, "data.prompt_len": 12})
    configs.save(cfg, os.path.join(out, "config.json"))
    write_stats(os.path.join(out, "stats.json"), load_stats_for(cfg))
    ckpt.save_params(out, 1, jax.device_get(policy.init(cfg.policy, jax.random.PRNGKey(0))))
    return out


def test_eval_cli_on_a_tiny_run(tiny_run, tiny_data, tmp_path):
    from wh0_jax.cli import main

    out = str(tmp_path / "ev")
    assert main(["eval", "--run", tiny_run, "--data", tiny_data, "--out", out, "--batch-size", "4",
                 "--quiet"]) == 0
    r = json.load(open(os.path.join(out, "eval_report.json")))
    assert r["episodes"] == 5 and not r["skipped"]
    d = r["hand_object_distance_cm"]
    assert d["gt_actions"]["mean"] < 0.01           # integration of the ground truth lands on the target
    assert r["target_error_cm"]["mean"] < 0.01      # the estimated target is the demo's object position
    assert 5 < d["no_model"]["mean"] < 60 and np.isfinite(d["policy"]["mean"])   # slots 36 cm ahead, ±24 cm
    assert set(d["per_source"]) == {"wmh", "teleop"}
    # The constant mean-chunk baseline: the stats' action_mean integrated from the wrist at t0.
    from wh0_jax import types
    from wh0_jax.data import read_stats
    from wh0_jax.train import evaluate as ev

    mean = np.asarray(read_stats(os.path.join(tiny_run, "stats.json"))["action_mean"], np.float64)
    m = mean[types.hand_slice("right")]
    eps = {e.episode_id: e for e in ev.read_split_episodes(tiny_data, "eval")}
    for row in r["per_episode"]:
        ep = eps[row["episode_id"]]
        p0, r0 = ep.state[row["t0"], :3], ep.state[row["t0"], 3:6]
        pos, _ = metrics.integrate_wrist(p0, r0, np.tile(m[:3], (CHUNK, 1)), np.tile(m[3:6], (CHUNK, 1)))
        assert abs(metrics.distance_cm(pos[row["steps"]], np.asarray(row["target_xyz"])) - row["mean_chunk_cm"]) < 1e-6
    assert np.isfinite(d["mean_chunk"]["mean"]) and "mean_chunk" in d["per_source"]["wmh"]
    assert 0 <= r["nearest_object_is_target"]["mean_chunk_rate"] <= 1
    assert {"all", "wmh", "teleop", "right_wrist", "right_joints"} <= set(r["action_mse"])
    # Frames: every 8th of 24 per episode plus the distance frame t0 = key - 16, so the chunk ends at the key frame.
    t0s = [e["t0"] for e in r["per_episode"]]
    assert all(e["t0"] == max(0, e["key_frame"] - CHUNK) and e["steps"] == e["key_frame"] - e["t0"]
               for e in r["per_episode"])
    assert r["evaluated_frames"] == sum(3 + (t % 8 != 0) for t in t0s)
    img = cv2.imread(os.path.join(out, "eval.png"))
    assert img is not None and img.shape[1] == 4 * 240 and img.shape[0] == 2 * 240 + 260


def test_eval_is_deterministic_and_batch_independent(tiny_run, tiny_data, tmp_path):
    """Same seed, same numbers; the padded last batch does not leak into the results."""
    from wh0_jax.train import eval_cli

    def go(bs, name):
        a = eval_cli.parse(["--run", tiny_run, "--data", tiny_data, "--out", str(tmp_path / name), "--batch-size",
                            str(bs), "--quiet", "--limit", "2"])
        return eval_cli.run_eval(a)

    a, b = go(4, "a"), go(4, "b")
    assert a["hand_object_distance_cm"] == b["hand_object_distance_cm"]
    assert a["episodes"] == 2 and a["evaluated_frames"] == sum(3 + (e["t0"] % 8 != 0) for e in a["per_episode"])
    nm = [e["no_model_cm"] for e in a["per_episode"]]
    c = go(16, "c")
    assert [e["no_model_cm"] for e in c["per_episode"]] == nm


def test_eval_of_the_exported_artifact_matches_the_run(tiny_run, tiny_data, tmp_path):
    from wh0_jax.cli import main

    art = str(tmp_path / "tiny.wh0")
    assert main(["export", "--run", tiny_run, "--out", art, "--platforms", "cpu"]) == 0
    for flag, path, name in (("--run", tiny_run, "r"), ("--artifact", art, "a")):
        assert main(["eval", flag, path, "--data", tiny_data, "--out", str(tmp_path / name), "--batch-size", "4",
                     "--quiet", "--limit", "3"]) == 0
    r, a = (json.load(open(tmp_path / n / "eval_report.json")) for n in ("r", "a"))
    for x, y in zip(r["per_episode"], a["per_episode"]):
        assert x["episode_id"] == y["episode_id"] and x["no_model_cm"] == y["no_model_cm"]
        assert abs(x["policy_cm"] - y["policy_cm"]) < 1e-3  # same preprocessing, same noise
    assert abs(r["action_mse"]["all"] - a["action_mse"]["all"]) < 1e-3 * r["action_mse"]["all"]


# --------------------------------------------------------------------------------------------------------------
# Proof of learning (slow: a full demo training on CPU)
# --------------------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_demo_training_beats_no_model_on_held_out_eval(tmp_path):
    """`wh0 train --config demo` (the backbone's referring pretraining, then the policy) then `wh0 eval`: on the
    held-out eval split (unseen colour-shape pairs) the policy's hand-object distance is well below the "No model"
    row and the constant mean action chunk, and its wrist ends nearest the named object, not the distractor, far
    above chance (measured: 8.3 cm against 41.4 and 25.9, 100% nearest against chance 50%; about 11 minutes on 2 CPU
    cores; docs/demo.md)."""
    from wh0_jax.cli import main

    data, run = str(tmp_path / "demo_data"), str(tmp_path / "run")
    assert main(["train", "--config", "demo", "--data", data, "--out", run, "--quiet"]) == 0
    pre = json.load(open(os.path.join(run, "pretrain", "referring.json")))
    assert pre["eval_accuracy"] > 0.9, pre                      # the backbone binds the word to its object
    assert main(["eval", "--run", run, "--data", data, "--quiet"]) == 0
    r = json.load(open(os.path.join(run, "eval", "eval_report.json")))
    d = r["hand_object_distance_cm"]
    assert r["episodes"] == 128  # the demo eval split: 96 WM-H + 32 teleop
    assert d["policy"]["mean"] < 0.5 * d["no_model"]["mean"], d
    assert d["policy"]["mean"] < 0.7 * d["mean_chunk"]["mean"], d      # sees more than a constant reach
    assert r["nearest_object_is_target"]["rate"] > 0.8, r["nearest_object_is_target"]   # grounded (chance 50%)
    assert d["gt_actions"]["mean"] < 0.01
