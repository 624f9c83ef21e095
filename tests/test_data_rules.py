"""The two chunk rules of make_sample on small synthetic episodes whose chunks are written out by hand: VITRA's
("vitra": per-hand ranges from the text segments, clipped windows, the extra frame) and ours ("episode_end")."""
import numpy as np
import pytest

from wh0_jax.data import episode as ep_lib
from wh0_jax.data import read_vitra_episode
from wh0_jax.data.geometry import matrix_from_euler
from wh0_jax.data.stats import identity_stats
from wh0_jax.types import CHUNK, LEFT, RIGHT

# Per-frame motion with a closed form: wrist at SLOPE[h] * f, rotated by 0.05 f about z, joint j bent by
# 0.01 f + 0.001 j about x. Camera = world, so a step a -> b is dt = SLOPE (b - a), dr = (0, 0, 0.05 (b - a)),
# theta_j = (0.01 b + 0.001 j, 0, 0).
SLOPE = {"left": np.array([-0.01, 0.02, 0.0]), "right": np.array([0.01, 0.03, -0.005])}
JOINTS = 0.001 * np.arange(15)


def _hand(n, kept, h):
    f = np.arange(n, dtype=np.float64)
    pose = np.zeros((n, 15, 3))
    pose[..., 0] = 0.01 * f[:, None] + JOINTS
    return {"rot": matrix_from_euler(np.stack([0 * f, 0 * f, 0.05 * f], -1)),
            "transl": SLOPE[h] * f[:, None] + [0, 0, 0.5], "pose": matrix_from_euler(pose),
            "kept": np.asarray(kept, bool), "betas": np.zeros(10)}


def _episode(n, *, kept=None, main=None, text=None, rule=None):
    kept = kept or {}
    hands = {h: _hand(n, kept.get(h, np.ones(n, bool)), h) for h in ("left", "right")}
    opt = {k: v for k, v in (("chunk_rule", rule), ("main_hand", main), ("hand_text", text)) if v is not None}
    k = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    return ep_lib.new_episode("syn", "wmh", "reach", k, (48, 64), hands, **opt)


def _step(h, a, b):
    """The hand-derived action of the transition a -> b (51 values)."""
    theta = np.zeros((15, 3))
    theta[:, 0] = 0.01 * b + JOINTS
    return np.concatenate([SLOPE[h] * (b - a), [0, 0, 0.05 * (b - a)], theta.reshape(-1)])


def _check(sample, h, pairs):
    """pairs: the 16 steps written out, (a, b) for a valid step, None for an invalid one."""
    sl = {"left": LEFT, "right": RIGHT}[h]
    assert len(pairs) == CHUNK
    want_valid = [p is not None for p in pairs]
    np.testing.assert_array_equal(sample["action_mask"][:, sl][:, 0] > 0, want_valid)
    assert np.all(sample["action_mask"][:, sl] == sample["action_mask"][:, sl][:, :1])  # per hand
    for k, p in enumerate(pairs):
        want = np.zeros(51) if p is None else _step(h, *p)
        np.testing.assert_allclose(sample["actions"][k, sl], want, atol=2e-6, err_msg=f"{h} step {k}")


def test_exact_end_vitra_keeps_a_zero_step_episode_end_masks_it():
    ep = _episode(20)
    # t + 15 == T - 1: VITRA's extra frame repeats frame 19, so step 15 is 19 -> 19, a valid zero wrist motion
    vitra = ep_lib.make_sample(ep, 4, rule="vitra")
    pairs = [(4 + k, 5 + k) for k in range(15)] + [(19, 19)]
    _check(vitra, "right", pairs)
    np.testing.assert_array_equal(vitra["actions"][15, RIGHT][:3], 0)                    # R R^T: zero to rounding
    np.testing.assert_allclose(vitra["actions"][15, RIGHT][3:6], 0, atol=1e-7)
    np.testing.assert_array_equal(vitra["actions"][15, RIGHT][6:], vitra["actions"][14, RIGHT][6:])
    # ours: step 15 would need frame 20, past the end: masked
    _check(ep_lib.make_sample(ep, 4, rule="episode_end"), "right", pairs[:15] + [None])
    assert ep_lib.make_sample(ep, 4)["action_mask"][15].sum() == 0   # our episodes default to episode_end


@pytest.mark.parametrize("rule", ["vitra", "episode_end"])
def test_overflow_has_end_minus_t_valid_steps(rule):
    ep = _episode(20)
    s = ep_lib.make_sample(ep, 10, rule=rule)       # 19 - 10 = 9 valid steps: 10 -> 11 ... 18 -> 19
    _check(s, "right", [(10 + k, 11 + k) if k < 9 else None for k in range(CHUNK)])
    _check(s, "left", [(10 + k, 11 + k) if k < 9 else None for k in range(CHUNK)])


@pytest.mark.parametrize("rule", ["vitra", "episode_end"])
def test_short_episode(rule):
    ep = _episode(5)
    _check(ep_lib.make_sample(ep, 0, rule=rule), "right", [(0, 1), (1, 2), (2, 3), (3, 4)] + [None] * 12)
    last = ep_lib.make_sample(ep, 4, rule=rule)
    _check(last, "right", [None] * CHUNK)
    assert last["state_mask"][RIGHT].all() and last["state"][RIGHT][0] == pytest.approx(0.04)


@pytest.mark.parametrize("rule", ["vitra", "episode_end"])
def test_gap_and_absent_hand(rule):
    kept = np.ones(20, bool)
    kept[7] = False
    ep = _episode(20, kept={"right": kept, "left": np.zeros(20, bool)})
    s = ep_lib.make_sample(ep, 3, rule=rule)        # window 3..18, extra frame 19: steps 6 -> 7 and 7 -> 8 masked
    _check(s, "right", [(3 + k, 4 + k) if k not in (3, 4) else None for k in range(CHUNK)])
    _check(s, "left", [None] * CHUNK)
    assert not s["state_mask"][LEFT].any() and np.all(s["state"][LEFT] == 0)
    at_gap = ep_lib.make_sample(ep, 7, rule=rule)
    assert not at_gap["state_mask"][RIGHT].any() and np.all(at_gap["state"][RIGHT] == 0)
    assert not at_gap["action_mask"][0].any()


def _vitra_file(tmp_path, n, main, text, name="Ego4D_syn_ep_000000"):
    """A VITRA annotation .npy of the synthetic motion (text in VITRA's (text, (start, end)) form)."""
    epi = {"extrinsics": np.broadcast_to(np.eye(4), (n, 4, 4)).copy(),
           "intrinsics": np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), "anno_type": main,
           "video_name": "syn", "video_decode_frame": list(range(n)),
           "text": {h: [(s, (a, b)) for s, a, b in segs] for h, segs in text.items()}}
    for h in ("left", "right"):
        d = _hand(n, np.ones(n, bool), h)
        epi[h] = {"global_orient_worldspace": d["rot"], "transl_worldspace": d["transl"], "hand_pose": d["pose"],
                  "kept_frames": np.ones(n, np.int64), "beta": np.zeros(10)}
    path = tmp_path / f"{name}.npy"
    np.save(path, epi, allow_pickle=True)
    return str(path)


def test_per_hand_text_ranges_bound_the_other_hand(tmp_path):
    text = {"right": [("pick up the cup", 0, 30)], "left": [("hold the lid", 5, 12), ("wipe the table", 20, 26)]}
    ep = read_vitra_episode(_vitra_file(tmp_path, 30, "right", text))
    # t = 6 lies in the left hand's segment [5, 12): its range is [5, 11], the main (right) hand's [0, 29].
    s = ep_lib.make_sample(ep, 6)
    _check(s, "left", [(6 + k, 7 + k) if k < 5 else None for k in range(CHUNK)])   # kept frames 12.. invalid
    _check(s, "right", [(6 + k, 7 + k) for k in range(CHUNK)])
    assert s["instruction"] == "Left hand: hold the lid. Right hand: pick up the cup."
    _check(ep_lib.make_sample(ep, 6, rule="episode_end"), "left", [(6 + k, 7 + k) for k in range(CHUNK)])
    # t = 11: the segment's last frame, no step stays inside it; t = 12: no segment holds it, range [0, 29].
    s11 = ep_lib.make_sample(ep, 11)
    _check(s11, "left", [None] * CHUNK)
    assert s11["state_mask"][LEFT].all()
    s12 = ep_lib.make_sample(ep, 12)
    _check(s12, "left", [(12 + k, 13 + k) for k in range(CHUNK)])
    assert s12["instruction"] == "Left hand: None. Right hand: pick up the cup."
    # t = 21 in [20, 26): range [20, 25], 4 valid steps.
    s21 = ep_lib.make_sample(ep, 21)
    _check(s21, "left", [(21 + k, 22 + k) if k < 4 else None for k in range(CHUNK)])
    assert s21["instruction"] == "Left hand: wipe the table. Right hand: pick up the cup."
    assert ep["instruction"] == "Left hand: None. Right hand: pick up the cup."   # frame 0's prompt


def test_exact_end_of_a_segment_and_a_left_main_hand(tmp_path):
    # Main hand left; the right hand's segment [2, 18) ends at 17 == 2 + 15: its last step is 17 -> 17, valid.
    text = {"left": [("stir the pot", 0, 25)], "right": [("hold the handle", 2, 18)]}
    ep = read_vitra_episode(_vitra_file(tmp_path, 40, "left", text))
    s = ep_lib.make_sample(ep, 2)
    _check(s, "right", [(2 + k, 3 + k) for k in range(15)] + [(17, 17)])
    _check(s, "left", [(2 + k, 3 + k) for k in range(CHUNK)])
    assert s["instruction"] == "Left hand: stir the pot. Right hand: hold the handle."
    # The main hand's window is the whole episode, whatever its own text segment.
    _check(ep_lib.make_sample(ep, 30), "left", [(30 + k, 31 + k) if k < 9 else None for k in range(CHUNK)])


def test_normalised_invalid_steps_are_exactly_zero(tmp_path):
    text = {"right": [("pick up the cup", 0, 30)], "left": [("hold the lid", 5, 12)]}
    ep = read_vitra_episode(_vitra_file(tmp_path, 30, "right", text))
    rng = np.random.default_rng(0)
    st = identity_stats()
    for k in st:
        st[k] = rng.normal(0, 1, st[k].shape) if k.endswith("mean") else rng.uniform(0.2, 2.0, st[k].shape)
    raw, norm = ep_lib.make_sample(ep, 6), ep_lib.make_sample(ep, 6, st)
    m = raw["action_mask"] > 0
    assert (~m[:, LEFT]).any() and np.all(raw["actions"][~m] == 0)
    assert np.all(norm["actions"][~m] == 0) and np.all(norm["state"][raw["state_mask"] == 0] == 0)
    want = (raw["actions"] - st["action_mean"]) / (st["action_std"] + 1e-7)
    np.testing.assert_allclose(norm["actions"][m], want[m], rtol=1e-5, atol=1e-5)


def test_bad_rules_and_segments_are_clear_errors(tmp_path):
    ep = _episode(10)
    with pytest.raises(ValueError, match="chunk rule 'nope'"):
        ep_lib.make_sample(ep, 0, rule="nope")
    with pytest.raises(ValueError, match=r"hand_text\['left'\]\[0\] covers frames \[4, 12\)"):
        _episode(10, main="right", text={"left": [("x", 4, 12)]})
    path = _vitra_file(tmp_path, 10, "right", {"right": [], "left": [("x", 0, 5)]})
    with pytest.raises(ValueError, match="no segment for the main hand 'right'"):
        read_vitra_episode(path)


def test_matches_vitras_own_get_item_frame(tmp_path, monkeypatch):
    """Every frame of VITRA-format episodes (gaps, a short episode, an absent hand, per-hand segments with exact
    ends, EgoExo4D) against VITRA's own `get_item_frame` + `transform_trajectory` (no images, no augmentation):
    masks, prompt and FoV equal, values to float32 rounding. Needs VITRA's source (microsoft/VITRA) at $VITRA_SRC
    and torch; skipped otherwise."""
    import json
    import os
    import sys
    import types

    src = os.environ.get("VITRA_SRC")
    if not src or not os.path.isdir(os.path.join(src, "vitra", "datasets")):
        pytest.skip("set VITRA_SRC to a checkout of microsoft/VITRA to compare with its dataset code")
    pytest.importorskip("torch")
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    monkeypatch.syspath_prepend(src)
    for name in ("utils3d", "decord"):   # image-only dependencies of VITRA's dataset module
        monkeypatch.setitem(sys.modules, name, types.ModuleType(name))
    for name, attr in (("vitra.datasets.video_utils", "load_video_decord"),
                       ("vitra.datasets.interp_utils", "interp_mano_state")):
        mod = types.ModuleType(name)
        setattr(mod, attr, None)
        monkeypatch.setitem(sys.modules, name, mod)
    from vitra.datasets.human_dataset import EpisodicDatasetCore
    from vitra.utils.data_utils import read_dataset_statistics

    from wh0_jax.data import read_stats

    rng = np.random.default_rng(0)
    cases = {  # id: (frames, main hand, text, frames not kept per hand)
        "Ego4D_gaps": (40, "right", {"right": [("pick the cup", (0, 40))],
                                     "left": [("hold the lid", (5, 12)), ("open it", (20, 37))]},
                       {"left": (8, 10), "right": (25, 27)}),
        "Ego4D_short": (5, "left", {"left": [("wave", (0, 5))], "right": []}, {}),
        "epic_absent": (20, "left", {"left": [("stir", (0, 20))], "right": [("", (0, 0))]}, {"right": (0, 20)}),
        "somethingsomethingv2_exact": (31, "right", {"right": [("push", (0, 31))],
                                                      "left": [("hold", (2, 18)), ("x", (18, 31))]}, {}),
        "EgoExo4D_crop": (18, "right", {"right": [("cut", (0, 18))], "left": [("grip", (0, 18))]}, {}),
    }
    for eid, (n, main, text, gaps) in cases.items():
        epi = {"extrinsics": np.tile(np.eye(4), (n, 1, 1)), "anno_type": main, "text": text, "video_name": "v",
               "video_decode_frame": list(range(n)),
               "intrinsics": (np.array([[412.5, 0, 704], [0, 412.5, 704], [0, 0, 1.0]]) if eid.startswith("EgoExo")
                              else np.array([[600.0, 0, 640], [0, 610.0, 360], [0, 0, 1]]))}
        epi["extrinsics"][:, :3, :3] = Rotation.from_rotvec(np.linspace(0, 0.5, n)[:, None] * [0.3, 1, -0.2]
                                                            ).as_matrix()
        epi["extrinsics"][:, :3, 3] = np.linspace(0, 0.2, n)[:, None] * [1, -0.5, 0.3]
        for h in ("left", "right"):
            kept = np.ones(n, np.int64)
            if h in gaps:
                kept[gaps[h][0]:gaps[h][1]] = 0
            epi[h] = {"beta": rng.normal(size=10), "kept_frames": kept,
                      "global_orient_worldspace": Rotation.random(n, random_state=int(rng.integers(1 << 30))
                                                                  ).as_matrix(),
                      "transl_worldspace": np.cumsum(rng.normal(0, 0.01, (n, 3)), 0) + [0, 0, 0.5],
                      "hand_pose": Rotation.from_rotvec(rng.normal(0, 0.4, (n * 15, 3))).as_matrix().reshape(
                          n, 15, 3, 3),
                      "joints_worldspace": rng.normal(size=(n, 21, 3))}
        np.save(tmp_path / f"{eid}.npy", epi, allow_pickle=True)
    stats = {f"{kind}_{h}": {"mean": rng.normal(size=d).tolist(), "std": rng.uniform(0.2, 2, d).tolist()}
             for kind, d in (("state", 61), ("action", 51)) for h in ("left", "right")}
    (tmp_path / "stats.json").write_text(json.dumps(stats))
    ours_stats = read_stats(str(tmp_path / "stats.json"))
    core = EpisodicDatasetCore.__new__(EpisodicDatasetCore)   # VITRA's sample code without its file index
    core.label_folder, core.augmentation, core.action_type, core.use_rel = str(tmp_path), False, "angle", False
    core.upsample_factor, core.state_mask_prob, core.load_images = 1.0, 0.0, False
    core.set_global_data_statistics(read_dataset_statistics(str(tmp_path / "stats.json")))
    for eid, (n, *_) in cases.items():
        ep = read_vitra_episode(str(tmp_path / f"{eid}.npy"))
        for t in range(n):
            v = core.get_item_frame(eid, t, action_past_window_size=0, action_future_window_size=CHUNK - 1,
                                    rel_mode="step", load_images=False)
            assert v["instruction"] == ep_lib.frame_instruction(ep, t), (eid, t)
            s = ep_lib.make_sample(ep, t, ours_stats)
            np.testing.assert_allclose(s["fov"], v["fov"], rtol=1e-6, err_msg=f"{eid} {t}")
            v = core.transform_trajectory(v, True)
            mask = v["action_mask"].numpy()
            np.testing.assert_array_equal(s["action_mask"] > 0, mask, err_msg=f"{eid} {t}")
            np.testing.assert_array_equal(s["state_mask"] > 0, v["current_state_mask"].numpy(), err_msg=f"{eid} {t}")
            assert np.all(s["actions"][~mask] == 0)
            np.testing.assert_allclose(s["actions"], v["action_list"].numpy(), atol=2e-6, err_msg=f"{eid} {t}")
            np.testing.assert_allclose(s["state"], v["current_state"].numpy(), atol=2e-6, err_msg=f"{eid} {t}")
