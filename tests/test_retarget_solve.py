"""Solvers: round trips, limits, warm starts, batching and gradients against finite differences."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wh0_jax import retarget as R
from wh0_jax.retarget import inspire, mano, solve

N = 64


def _random_q6(n, variant="dexurdf", seed=0):
    lo, hi = R.limits(variant)
    return (lo + (hi - lo) * np.random.default_rng(seed).uniform(size=(n, 6))).astype(np.float32)


def _tips(q, hand="right", variant="dexurdf"):
    return np.asarray(R.inspire_fk(q, hand, variant))[..., list(R.TIPS), :]


@pytest.fixture(scope="module")
def round_trip():
    q = _random_q6(N, seed=0)
    pose = R.inspire_to_mano(q)
    return q, np.asarray(pose), np.asarray(R.mano_to_inspire(pose))


def test_round_trip_recovers_joints_and_fingertips(round_trip):
    q, pose, q2 = round_trip
    assert pose.shape == (N, 48) and q2.shape == (N, 6)
    joint_err = np.abs(q2 - q).mean()
    tip_err = np.linalg.norm(_tips(q2) - _tips(q), axis=-1).mean()
    print(f"\nround trip right/dexurdf: joints {joint_err:.4f} rad (max {np.abs(q2 - q).max():.4f}), "
          f"fingertips {1000 * tip_err:.2f} mm")
    assert joint_err < 0.02
    assert tip_err < 0.003


def test_robot_to_mano_overlays_the_robot(round_trip):
    q, pose, _ = round_trip
    # pose[:3] carries the wrist correction: MANO's fingertips (scaled) land on the robot's, in the robot frame
    s = np.asarray(R.load_config().retarget.scaling)[:, None]
    mk = np.asarray(R.mano_fk(pose))[:, 16:21] * s
    err = np.linalg.norm(mk - _tips(q), axis=-1)
    assert err.mean() < 0.002
    # the fitted MANO poses stay natural: no finger twist, DIP follows PIP in sign
    p = pose[:, 3:].reshape(N, 15, 3)
    assert np.abs(p[:, :12, 0]).max() < 1e-6
    assert (p[:, [2, 5, 8, 11], 2] > -0.3).all()


@pytest.mark.parametrize("hand,variant", [("left", "dexurdf"), ("right", "unitree")])
def test_round_trip_left_hand_and_unitree_variant(hand, variant):
    q = _random_q6(N, variant, seed=1)
    q2 = np.asarray(R.mano_to_inspire(R.inspire_to_mano(q, hand, variant=variant), hand, variant=variant))
    assert np.abs(q2 - q).mean() < 0.02
    assert np.linalg.norm(_tips(q2, hand, variant) - _tips(q, hand, variant), axis=-1).mean() < 0.003


def test_mano_to_inspire_on_natural_grasps_within_limits():
    rng = np.random.default_rng(2)
    pose = mano.grasp_poses(rng.uniform(0, 0.7, size=(N, 5)), rng.normal(0, 0.05, size=(N, 4)))
    q = np.asarray(R.mano_to_inspire(pose))
    lo, hi = R.limits()
    assert (q >= lo - 1e-6).all() and (q <= hi + 1e-6).all()
    err = np.asarray(solve.tip_error(pose, q))
    print(f"\nnatural grasps -> Inspire: fingertip vector error mean {1000 * err.mean():.1f} mm")
    # the two hands differ (long palm, short fingers, no abduction): the error is the kinematic gap, bounded
    assert err.mean() < 0.04
    # closing the human hand closes the robot's
    q_open = np.asarray(R.mano_to_inspire(mano.grasp_poses(np.zeros(5))))
    q_half = np.asarray(R.mano_to_inspire(mano.grasp_poses(np.full(5, 0.5))))
    assert (q_half[2:] > q_open[2:] + 0.3).all()


def test_warm_start_and_sequence_smoothness(round_trip):
    q, pose, q2 = round_trip
    # a warm start at the solution stays there
    q3 = np.asarray(R.mano_to_inspire(pose, q_init=q2))
    assert np.abs(q3 - q2).max() < 0.02
    # a smooth trajectory: the sequence solver tracks it and its steps are no rougher than the cold solves'
    t = np.linspace(0, np.pi, 24)[:, None]
    traj = (0.5 * (1 - np.cos(t)) * np.array([[0.8, 0.5, 0.6, 0.7, 0.8, 0.9]])
            + 0.05 * np.array([[0.9, 0.1, 0.2, 0.3, 0.2, 0.4]])).astype(np.float32)
    poses = R.inspire_to_mano(traj)
    seq = np.asarray(R.mano_to_inspire_sequence(poses))
    cold = np.asarray(R.mano_to_inspire(poses))
    assert np.abs(seq - traj).mean() < 0.02
    assert np.abs(np.diff(seq, 2, axis=0)).mean() <= np.abs(np.diff(cold, 2, axis=0)).mean() + 1e-3


def test_batching_leading_dims_and_vmap(round_trip):
    q, pose, q2 = round_trip
    q_b = np.asarray(R.mano_to_inspire(pose.reshape(8, 8, 48)))
    np.testing.assert_allclose(q_b.reshape(N, 6), q2, atol=1e-5)
    q_v = np.asarray(jax.vmap(R.mano_to_inspire)(jnp.asarray(pose.reshape(8, 8, 48))))
    # vmap compiles the lanes as [8, 8], not [64]: float32 rounding differs, and after the fixed LM iterations the
    # solutions differ by up to ~1.2e-4 rad on some CPUs: 5e-4 is still 40x inside the round trip's 0.02 rad.
    np.testing.assert_allclose(q_v.reshape(N, 6), q2, atol=5e-4)
    one = np.asarray(R.mano_to_inspire(pose[5]))
    np.testing.assert_allclose(one, q2[5], atol=5e-4)
    with pytest.raises(ValueError, match="48"):
        R.mano_to_inspire(np.zeros((2, 45)))


def test_gradients_match_finite_differences():
    rng = np.random.default_rng(3)
    pose = np.asarray(mano.grasp_poses(np.array([0.3, 0.35, 0.4, 0.3, 0.25])), np.float32)
    w = jnp.asarray(rng.normal(size=6), jnp.float32)
    v = np.zeros(48, np.float32)
    v[3:] = rng.normal(size=45)
    v /= np.linalg.norm(v)

    def f(p):
        return jnp.sum(w * R.mano_to_inspire(p))

    # jit(grad): the whole reverse pass one program (grad of the jitted solver alone compiles its linearisation
    # and its transpose apart, half as much again to compile); the same derivative
    g = np.asarray(jax.jit(jax.grad(f))(jnp.asarray(pose)))
    eps = 2e-3
    fd = (float(f(pose + eps * v)) - float(f(pose - eps * v))) / (2 * eps)
    assert np.abs(g[:3]).max() == 0.0                     # the global orient does not enter
    assert float(g @ v) == pytest.approx(fd, rel=0.05, abs=2e-3)

    q = jnp.asarray([0.6, 0.3, 0.5, 0.7, 0.9, 1.1], jnp.float32)
    u = jnp.asarray(rng.normal(size=48), jnp.float32)
    dq = jnp.asarray(rng.normal(size=6), jnp.float32)
    dq = dq / jnp.linalg.norm(dq)

    def h(x):
        return jnp.sum(u * R.inspire_to_mano(x))

    gq = np.asarray(jax.jit(jax.grad(h))(q))
    fdq = (float(h(q + eps * dq)) - float(h(q - eps * dq))) / (2 * eps)
    assert float(gq @ np.asarray(dq)) == pytest.approx(fdq, rel=0.05, abs=2e-3)


def test_lanes_solver_matches_the_per_frame_mjx_reference():
    # the batch-lanes LM (chunked on the CPU past 512 frames) against the vmapped per-frame LM on mjx.kinematics
    rng = np.random.default_rng(4)
    pose = np.asarray(mano.grasp_poses(rng.uniform(0, 0.7, size=(600, 5)), rng.normal(0, 0.05, size=(600, 4))),
                      np.float32)
    q = np.asarray(R.mano_to_inspire(pose))
    q_ref = np.asarray(R.mano_to_inspire(pose, impl="mjx"))
    assert np.abs(q - q_ref).max() < 2e-3
    q_init = np.clip(q_ref + 0.05, *R.limits()).astype(np.float32)
    qw = np.asarray(R.mano_to_inspire(pose[:64], q_init=q_init[:64]))
    qw_ref = np.asarray(R.mano_to_inspire(pose[:64], q_init=q_init[:64], impl="mjx"))
    assert np.abs(qw - qw_ref).max() < 2e-3


def test_a_joint_held_at_its_limit_does_not_stall_the_others(tmp_path):
    # dex's objective (wrist -> tip only) on closing grasps drives the thumb yaw to its upper limit; clipping a full
    # step there used to hold the thumb pitch at 0 for tens of iterations (24.83 mm at 8 iterations, 24.66 at 60)
    raw = json.loads((inspire.ASSETS / "inspire_dexurdf.json").read_text())
    raw["retarget"]["tip_to_tip_weight"] = 0.0
    path = tmp_path / "inspire_wrist_tip.json"
    path.write_text(json.dumps(raw))
    t = np.linspace(0, 2 * np.pi, 200)[:, None]
    pose = mano.grasp_poses(0.35 * (1 - np.cos(t + np.array([[0.0, 0.2, 0.4, 0.6, 0.8]]))))
    e8 = float(np.asarray(solve.tip_error(pose, R.mano_to_inspire(pose, variant=str(path), iters=8))).mean())
    e60 = float(np.asarray(solve.tip_error(pose, R.mano_to_inspire(pose, variant=str(path), iters=60))).mean())
    assert e8 < e60 + 5e-5
