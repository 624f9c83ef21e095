"""Kinematics of both hands: MJX vs MuJoCo, the lean FK vs MJX, coupling, mirroring, MANO FK vs a NumPy loop."""
import pickle
import sys
import types

import mujoco
import numpy as np
import pytest

from wh0_jax import retarget as R
from wh0_jax.retarget import frames, inspire, mano, urdf


def _random_q6(n, variant="dexurdf", seed=0):
    lo, hi = R.limits(variant)
    return (lo + (hi - lo) * np.random.default_rng(seed).uniform(size=(n, 6))).astype(np.float32)


@pytest.mark.parametrize("hand,variant", [("right", "dexurdf"), ("left", "dexurdf"), ("right", "unitree")])
def test_mjx_matches_mj_kinematics(hand, variant):
    q6 = _random_q6(16, variant, seed=1)
    kp = np.asarray(R.inspire_fk(q6, hand, variant))
    k = inspire._kin(hand, variant)
    d = mujoco.MjData(k.mj)
    q12 = np.asarray(R.expand(q6.astype(np.float64), variant))
    for i in range(len(q6)):
        d.qpos[k.qadr] = q12[i]
        mujoco.mj_kinematics(k.mj, d)
        np.testing.assert_allclose(kp[i], d.site_xpos[k.site_ids], atol=2e-6)


def test_chain_fk_matches_mjx_and_urdf_tree():
    q6 = _random_q6(32, seed=2)
    np.testing.assert_allclose(R.inspire_fk(q6, impl="chain"), R.inspire_fk(q6), atol=2e-6)
    # the URDF export describes the same tree: its tips, through pinocchio when present
    pin = pytest.importorskip("pinocchio")
    m = pin.buildModelFromXML(urdf.build_urdf("right"))
    d = m.createData()
    q12 = np.asarray(R.expand(q6[0].astype(np.float64)))
    qp = np.zeros(m.nq)
    for i, n in enumerate(R.JOINTS):
        qp[m.idx_qs[m.getJointId(n)]] = q12[i]
    pin.forwardKinematics(m, d, qp)
    pin.updateFramePlacements(m, d)
    kp = np.asarray(R.inspire_fk(q6[0]))
    for n in ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "pinky_tip"):
        np.testing.assert_allclose(d.oMf[m.getFrameId(n)].translation, kp[R.KEYPOINTS.index(n)], atol=2e-6)


def test_shapes_and_12_joint_input():
    q6 = _random_q6(6, seed=3).reshape(2, 3, 6)
    kp = R.inspire_fk(q6)
    assert kp.shape == (2, 3, len(R.KEYPOINTS), 3)
    np.testing.assert_allclose(R.inspire_fk(R.expand(q6)), kp, atol=1e-7)
    with pytest.raises(ValueError, match="shape"):
        R.inspire_fk(np.zeros((2, 7)))


def test_coupling_numbers_of_both_variants():
    q6 = np.array([0.3, 0.5, 1.0, 0.2, 0.0, 1.47])
    q = np.asarray(R.expand(q6, "dexurdf"))
    np.testing.assert_allclose(q[:4], [0.3, 0.5, 1.334 * 0.5, 0.667 * 0.5], rtol=1e-6)
    np.testing.assert_allclose(q[5::2], 1.06399 * q6[2:] - 0.04545, rtol=1e-5, atol=1e-7)
    q = np.asarray(R.expand(q6, "unitree"))
    np.testing.assert_allclose(q[2:4], [1.6 * 0.5, 2.4 * 0.5], rtol=1e-6)
    np.testing.assert_allclose(q[5::2], q6[2:], rtol=1e-6)
    assert R.limits("dexurdf")[1].tolist() == pytest.approx([1.308, 0.6, 1.47, 1.47, 1.47, 1.47])
    with pytest.raises(FileNotFoundError, match="known variants"):
        R.load_config("nope")


def test_shipped_mjcf_is_generated_geometry_and_open_hand_dimensions():
    for hand in ("right", "left"):
        assert (inspire.ASSETS / f"inspire_{hand}.xml").read_text() == inspire.build_mjcf(hand)
    kp = np.asarray(R.inspire_fk(np.zeros(6)))
    base = kp[R.KEYPOINTS.index("middle_proximal")]
    tip = kp[R.KEYPOINTS.index("middle_tip")]
    assert base[2] == pytest.approx(0.140, abs=1e-6)
    assert np.linalg.norm(tip - base) == pytest.approx(0.0321 + 0.0483, abs=2e-3)  # slight -0.045 rad extension


def test_left_inspire_is_mirror_of_right():
    q6 = _random_q6(8, seed=4)
    np.testing.assert_allclose(R.inspire_fk(q6, "left"), np.asarray(R.inspire_fk(q6, "right")) * [-1, 1, 1],
                               atol=2e-6)


def _mano_reference(pose, rest):
    """Float64 NumPy MANO chain, joint by joint (the textbook loop)."""
    def rod(a):
        t = np.linalg.norm(a)
        if t < 1e-12:
            return np.eye(3)
        k = a / t
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K
    Rs = [rod(a) for a in pose.reshape(16, 3)]
    G, t = [None] * 16, [None] * 16
    for i, p in enumerate(mano.PARENTS):
        G[i], t[i] = (Rs[0], np.zeros(3)) if p < 0 else (G[p] @ Rs[i], t[p] + G[p] @ (rest[i] - rest[p]))
    tips = [t[j] + G[j] @ (rest[16 + n] - rest[j]) for n, j in enumerate(mano.TIP_PARENTS)]
    return np.stack(t + tips)


def test_mano_fk_matches_numpy_reference_and_mirror():
    rng = np.random.default_rng(5)
    pose = (0.4 * rng.normal(size=(4, 48))).astype(np.float32)
    rest = mano.builtin_skeleton().rest
    kp = np.asarray(R.mano_fk(pose))
    assert kp.shape == (4, 21, 3)
    for i in range(4):
        np.testing.assert_allclose(kp[i], _mano_reference(pose[i].astype(np.float64), rest), atol=2e-6)
    np.testing.assert_allclose(R.mano_fk(np.zeros(48)), rest, atol=1e-7)
    np.testing.assert_allclose(R.mano_fk(R.mirror_pose(pose), "left"), kp * [-1, 1, 1], atol=2e-6)
    assert mano.PARENTS == (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)


def test_mano_skeleton_proportions_and_flexion_sign():
    rest = mano.builtin_skeleton().rest
    hand_length = np.linalg.norm(rest[18])            # wrist -> middle tip, flat hand
    assert hand_length == pytest.approx(mano.HAND_LENGTH, rel=0.01)
    assert rest[17, 0] < 0 and rest[16, 2] > rest[17, 2] > rest[20, 2]   # fingers -x, thumb side +z
    pose = np.zeros(48, np.float32)
    pose[3 * 4 + 2] = 1.0                             # middle1 about +z
    kp = np.asarray(R.mano_fk(pose))
    assert kp[18, 1] < -0.05                          # flexes to the palm (-y)


class _FakeCh:
    """A chumpy-like object: pickles with an `x` array in its state, under a chumpy module name."""

    def __init__(self, x):
        self.x = x

    def __getstate__(self):
        return {"x": self.x}


def test_load_mano_without_chumpy(tmp_path, monkeypatch):
    rest = mano.builtin_skeleton().rest
    v = np.zeros((778, 3))
    v[list(mano.TIP_VERTICES)] = rest[16:] + 0.1
    v[:16] = rest[:16] + 0.1
    jr = np.zeros((16, 778))
    jr[np.arange(16), np.arange(16)] = 1.0
    mod = types.ModuleType("chumpy.ch")
    _FakeCh.__module__ = "chumpy.ch"
    mod.Ch = _FakeCh
    _FakeCh.__qualname__ = "Ch"
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", mod)
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(pickle.dumps({"v_template": _FakeCh(v), "J_regressor": jr, "f": np.zeros((1, 3))}))
    monkeypatch.delitem(sys.modules, "chumpy.ch")
    monkeypatch.delitem(sys.modules, "chumpy")
    sk = R.load_mano(path)
    assert sk.hand == "right"
    np.testing.assert_allclose(sk.rest, rest, atol=1e-9)   # wrist-relative, tips from the tip vertices
    np.testing.assert_allclose(R.mano_fk(np.zeros(48), skeleton=sk), rest, atol=1e-6)
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps({"v_template": v}))
    with pytest.raises(ValueError, match="J_regressor"):
        R.load_mano(bad)


def test_frames_wrist_correction_and_camera():
    for hand in ("right", "left"):
        Rc = R.wrist_correction(hand)
        np.testing.assert_allclose(Rc @ Rc.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(Rc) == pytest.approx(1.0)
    Rr = R.wrist_correction("right")
    np.testing.assert_allclose(Rr @ [0, 0, 1], [-1, 0, 0])     # Inspire distal -> MANO distal (-x)
    np.testing.assert_allclose(Rr @ [1, 0, 0], [0, 0, 1])      # thumb side -> thumb side
    # open hands point the same way once the correction is applied (right and left)
    for hand in ("right", "left"):
        a = np.asarray(frames.inspire_to_mano_frame(R.inspire_fk(np.zeros(6), hand)[R.TIPS[2]], hand))
        b = np.asarray(R.mano_fk(np.zeros(48), hand)[18])
        assert np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b) > 0.99
    # base -> camera, and the wrist pose composed into MANO's global orient
    T_cb = np.eye(4)
    T_cb[:3, :3] = mano.np.asarray(mano.axis_angle_to_matrix(np.array([0.1, -0.4, 0.3])))
    T_cb[:3, 3] = [0.2, -0.1, 0.5]
    T_bw = np.eye(4)
    T_bw[:3, :3] = np.asarray(mano.axis_angle_to_matrix(np.array([-0.7, 0.2, 0.5])))
    T_bw[:3, 3] = [0.3, 0.0, 0.1]
    pts = np.asarray(R.inspire_fk(np.zeros(6)))
    cam = np.asarray(R.base_to_camera(frames.transform_points(T_bw, pts), T_cb))
    pos, go = R.wrist_in_camera(T_bw, T_cb)
    np.testing.assert_allclose(pos, cam[0], atol=1e-6)
    # MANO keypoints posed with that global orient land on the robot's (directions agree)
    pose = np.zeros(48, np.float32)
    pose[:3] = np.asarray(go)
    mk = np.asarray(R.mano_fk(pose)) + np.asarray(pos)
    v_robot = cam[R.TIPS[2]] - cam[0]
    v_mano = mk[18] - mk[0]
    assert np.dot(v_robot, v_mano) / np.linalg.norm(v_robot) / np.linalg.norm(v_mano) > 0.99
