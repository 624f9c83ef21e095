"""Action / state maths of make_sample against a float64 loop reference; masks; stats; VITRA episode reading."""
import json

import numpy as np
import pytest

from wh0_jax.data import episode as ep_lib
from wh0_jax.data import geometry, read_stats, read_vitra_episode, write_stats
from wh0_jax.types import ACTION_DIM, CHUNK, LEFT, RIGHT, STATE_DIM

Rotation = pytest.importorskip("scipy.spatial.transform").Rotation


def _random_episode(seed=0, n=40, left_gap=(10, 14), moving_camera=True):
    rng = np.random.default_rng(seed)
    hands = {}
    for h in ("left", "right"):
        kept = np.ones(n, bool)
        if h == "left":
            kept[left_gap[0]:left_gap[1]] = False
        hands[h] = {"rot": Rotation.random(n, random_state=seed + len(h)).as_matrix(),
                    "transl": np.cumsum(rng.normal(0, 0.01, (n, 3)), 0) + [0, 0, 0.5],
                    "pose": Rotation.from_rotvec(rng.normal(0, 0.4, (n * 15, 3))).as_matrix().reshape(n, 15, 3, 3),
                    "kept": kept, "betas": rng.normal(size=10)}
    ext = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    if moving_camera:
        ext[:, :3, :3] = Rotation.from_rotvec(np.linspace(0, 0.6, n)[:, None] * [0.3, 1.0, -0.2]).as_matrix()
        ext[:, :3, 3] = np.linspace(0, 0.2, n)[:, None] * [1.0, -0.5, 0.3]
    k = np.array([[300.0, 0, 320], [0, 310.0, 240], [0, 0, 1]])
    return ep_lib.new_episode("synthetic", "wmh", "pick the cup", k, (480, 640), hands, extrinsics=ext)


def _reference(ep, t, chunk=CHUNK):
    """Step-by-step float64 reference of VITRA's step action (SciPy Euler), written independently."""
    n = ep_lib.num_frames(ep)
    r_wc, t_wc = ep["extrinsics"][t][:3, :3], ep["extrinsics"][t][:3, 3]
    state = np.zeros(STATE_DIM)
    smask = np.zeros(STATE_DIM)
    act = np.zeros((chunk, ACTION_DIM))
    amask = np.zeros((chunk, ACTION_DIM))
    for h, sl in (("left", LEFT), ("right", RIGHT)):
        kept = ep[f"{h}_kept"]
        if kept[t]:
            r_cam = r_wc @ ep[f"{h}_rot"][t]
            state[sl] = np.concatenate([r_wc @ ep[f"{h}_transl"][t] + t_wc,
                                        Rotation.from_matrix(r_cam).as_euler("xyz"),
                                        Rotation.from_matrix(ep[f"{h}_pose"][t]).as_euler("xyz").reshape(-1)])
            smask[sl] = 1
        for i in range(chunk):
            a, b = t + i, t + i + 1
            if b >= n or not (kept[a] and kept[b]):
                continue
            ra, rb = r_wc @ ep[f"{h}_rot"][a], r_wc @ ep[f"{h}_rot"][b]
            ta, tb = r_wc @ ep[f"{h}_transl"][a] + t_wc, r_wc @ ep[f"{h}_transl"][b] + t_wc
            act[i, sl] = np.concatenate([tb - ta, Rotation.from_matrix(rb @ ra.T).as_euler("xyz"),
                                         Rotation.from_matrix(ep[f"{h}_pose"][b]).as_euler("xyz").reshape(-1)])
            amask[i, sl] = 1
    return state, smask, act, amask


@pytest.mark.parametrize("t", [0, 5, 9, 13, 24, 30, 38, 39])
def test_make_sample_matches_float64_reference(t):
    ep = _random_episode()
    s = ep_lib.make_sample(ep, t)
    state, smask, act, amask = _reference(ep, t)
    assert s["state"].shape == (STATE_DIM,) and s["actions"].shape == (CHUNK, ACTION_DIM)
    np.testing.assert_array_equal(s["state_mask"], smask)
    np.testing.assert_array_equal(s["action_mask"], amask)
    np.testing.assert_allclose(s["state"], state, atol=2e-6)      # float32 output of float64 maths
    np.testing.assert_allclose(s["actions"], act, atol=2e-6)


def test_masks_at_episode_end_and_absent_hand():
    ep = _random_episode(moving_camera=False)
    n = ep_lib.num_frames(ep)
    last = ep_lib.make_sample(ep, n - 1)
    assert last["action_mask"].sum() == 0 and np.all(last["actions"] == 0)   # no frame after the last
    s = ep_lib.make_sample(ep, n - CHUNK)
    # steps 0..14 have a next frame, step 15 would need frame n: masked
    assert s["action_mask"][:CHUNK - 1, RIGHT].all() and not s["action_mask"][CHUNK - 1].any()
    assert s["action_mask"][:, 102:].sum() == 0 and s["state_mask"][102:].sum() == 0  # padding / betas off
    s = ep_lib.make_sample(ep, 8)    # left hand not kept on frames 10..13: steps (9->10)..(13->14) masked
    np.testing.assert_array_equal(s["action_mask"][:, LEFT][:, 0], [1, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1])
    assert s["action_mask"][:, RIGHT].all()
    s = ep_lib.make_sample(ep, 11)
    assert s["state_mask"][LEFT].sum() == 0 and np.all(s["state"][LEFT] == 0)


def test_world_frame_change_matches_camera_frame_episode():
    # The same motion given as world poses + extrinsics, or directly in the camera frame of a static camera.
    ep = _random_episode(moving_camera=False)
    ext = np.eye(4)
    ext[:3, :3] = Rotation.from_rotvec([0.2, -0.5, 0.1]).as_matrix()
    ext[:3, 3] = [0.1, 0.2, -0.3]
    world = dict(ep)
    world["extrinsics"] = np.repeat(np.linalg.inv(ext)[None], ep_lib.num_frames(ep), 0)
    for h in ("left", "right"):
        world[f"{h}_rot"] = ext[:3, :3] @ ep[f"{h}_rot"]
        world[f"{h}_transl"] = ep[f"{h}_transl"] @ ext[:3, :3].T + ext[:3, 3]
    a, b = ep_lib.make_sample(ep, 3), ep_lib.make_sample(world, 3)
    np.testing.assert_allclose(a["actions"], b["actions"], atol=1e-5)
    np.testing.assert_allclose(a["state"], b["state"], atol=1e-5)


def test_euler_and_axis_angle_match_scipy():
    q = Rotation.random(500, random_state=3)
    np.testing.assert_allclose(geometry.euler_from_matrix(q.as_matrix()), q.as_euler("xyz"), atol=1e-12)
    e = np.random.default_rng(0).uniform(-3, 3, (200, 3))
    np.testing.assert_allclose(geometry.matrix_from_euler(e), Rotation.from_euler("xyz", e).as_matrix(), atol=1e-12)
    v = np.random.default_rng(1).normal(size=(200, 3))
    np.testing.assert_allclose(geometry.matrix_from_axis_angle(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def test_fov_uses_centre_square_crop():
    k = np.array([[300.0, 0, 320], [0, 300.0, 240], [0, 0, 1]])
    fov = ep_lib.fov_of(k, (480, 640))
    np.testing.assert_allclose(fov, [2 * np.arctan(240 / 300)] * 2, rtol=1e-6)   # 480 x 480 crop


def test_nan_rejected_with_episode_id():
    ep = _random_episode()
    ep["right_transl"][7, 1] = np.nan
    with pytest.raises(ValueError, match=r"episode synthetic: field 'right_transl' has NaN"):
        ep_lib.validate_episode(ep)
    del ep["right_kept"]
    with pytest.raises(KeyError, match="right_kept"):
        ep_lib.validate_episode(ep)


def test_normalisation_and_vitra_stats_format(tmp_path):
    rng = np.random.default_rng(0)
    vitra = {"state_right": {"mean": rng.normal(size=61).tolist(), "std": rng.uniform(0.5, 2, 61).tolist()},
             "action_right": {"mean": rng.normal(size=51).tolist(), "std": rng.uniform(0.5, 2, 51).tolist()},
             "num_traj": 7}
    p = tmp_path / "vitra_stats.json"
    p.write_text(json.dumps(vitra))
    st = read_stats(str(p))
    np.testing.assert_allclose(st["action_mean"][RIGHT], vitra["action_right"]["mean"])
    np.testing.assert_allclose(st["state_std"][RIGHT], vitra["state_right"]["std"][:51])
    np.testing.assert_allclose(st["action_std"][LEFT], 1e-4)   # VITRA's fill for a missing left hand
    ep = _random_episode()
    raw, norm = ep_lib.make_sample(ep, 4), ep_lib.make_sample(ep, 4, st)
    m = raw["action_mask"] > 0
    expect = (raw["actions"] - st["action_mean"]) / (st["action_std"] + 1e-7)
    np.testing.assert_allclose(norm["actions"][m], expect[m], rtol=1e-5, atol=1e-4)
    assert np.all(norm["actions"][~m] == 0) and np.all(norm["state"][raw["state_mask"] == 0] == 0)
    back = ep_lib.denormalize_actions(norm["actions"], st)
    np.testing.assert_allclose(back[:, RIGHT], raw["actions"][:, RIGHT], atol=1e-5)
    # Our writer emits the same format, and it round-trips.
    write_stats(str(tmp_path / "ours.json"), st)
    again = read_stats(str(tmp_path / "ours.json"))
    for k in st:
        np.testing.assert_allclose(again[k], st[k])
    assert len(json.loads((tmp_path / "ours.json").read_text())["state_left"]["mean"]) == 61


def test_read_vitra_episode(tmp_path):
    ep = _random_episode()
    n = ep_lib.num_frames(ep)
    epi = {"extrinsics": ep["extrinsics"], "intrinsics": ep["intrinsics"], "anno_type": "right",
           "video_name": "vid", "video_decode_frame": list(range(n)),
           "text": {"right": [("pick the cup", (0, n))], "left": []}}
    for h in ("left", "right"):
        epi[h] = {"global_orient_worldspace": ep[f"{h}_rot"], "transl_worldspace": ep[f"{h}_transl"],
                  "hand_pose": ep[f"{h}_pose"], "kept_frames": ep[f"{h}_kept"].astype(int).tolist(),
                  "beta": ep[f"{h}_betas"]}
    path = tmp_path / "Ego4D_vid_ep_000001.npy"
    np.save(path, epi, allow_pickle=True)
    got = read_vitra_episode(str(path))
    assert got["episode_id"] == "Ego4D_vid_ep_000001"
    assert got["instruction"] == "Left hand: None. Right hand: pick the cup."
    assert got["image_hw"] == (480, 640)
    assert (got["chunk_rule"], got["framing"], got["main_hand"]) == ("vitra", "vitra", "right")
    for t in (0, 20, n - 2, n - CHUNK):
        a, b = ep_lib.make_sample(ep, t, rule="vitra", framing="vitra"), ep_lib.make_sample(got, t)
        for k in ("state", "state_mask", "actions", "action_mask", "fov"):
            np.testing.assert_array_equal(a[k], b[k])
        assert b["instruction"] == got["instruction"]
    del epi["right"]["hand_pose"]
    np.save(path, epi, allow_pickle=True)
    with pytest.raises(KeyError, match=r"Ego4D_vid_ep_000001.npy: missing field right.hand_pose"):
        read_vitra_episode(str(path))
