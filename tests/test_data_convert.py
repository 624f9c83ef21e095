"""Converters (episode folders, LeRobot, VITRA) -> shards -> loader; the demo dataset round-trips through shards."""
import dataclasses
import json
import os

import cv2
import numpy as np
import pytest

from wh0_jax.configs import registry
from wh0_jax.data import build_demo, decode_sample, make_loader, make_sample, read_manifest, records
from wh0_jax.data.convert import compute_dataset_stats, convert, iter_samples
from wh0_jax.data.demo import EVAL_PAIRS, make_demo_episode
from wh0_jax.data.geometry import axis_angle_from_matrix
from wh0_jax.data.stats import read_stats

COUNTS = {"train": {"wmh": 3, "teleop": 2}, "eval": {"wmh": 2, "teleop": 1}}


def _cfg(data_dir, **data):
    cfg = registry.get("tiny")
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=data_dir, **data))


def test_demo_round_trips_through_shards(tmp_path):
    out = build_demo(str(tmp_path / "demo"), seed=3, image_size=64, counts=COUNTS)
    m = read_manifest(out)
    assert m["counts"]["train"] == {"wmh": 72, "wmh_ea": 18, "teleop": 48}   # 24 frames an episode
    by_id = {}
    for sh in m["splits"]["train"] + m["splits"]["eval"]:
        path = os.path.join(out, sh["path"])
        r = records.open_reader(path)
        for i, raw in enumerate(r.read(list(range(sh["count"])))):
            s = decode_sample(raw, f"{path}: record {i}")
            by_id.setdefault(s["header"]["episode_id"], []).append(s)
    ep, render = make_demo_episode(3, "train", "wmh", 1, 64)
    for s in by_id[ep["episode_id"]]:
        ref = make_sample(ep, s["header"]["t"])
        for k in ("state", "state_mask", "actions", "action_mask", "fov"):
            np.testing.assert_array_equal(s[k], ref[k], err_msg=k)
        img = cv2.imdecode(np.frombuffer(s["image_jpeg"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        assert np.abs(img.astype(int) - render(s["header"]["t"]).astype(int)).mean() < 6   # JPEG only
    # EA samples: same actions as their WM-H frames, other pixels (robot hand)
    ea = by_id[ep["episode_id"] + "_ea"]
    assert [s["header"]["t"] for s in ea] == list(range(2, 24, 4))
    wmh = {s["header"]["t"]: s for s in by_id[ep["episode_id"]]}
    for s in ea:
        np.testing.assert_array_equal(s["actions"], wmh[s["header"]["t"]]["actions"])
        assert s["image_jpeg"] != wmh[s["header"]["t"]]["image_jpeg"]
    # The wrist ends at the named object's 3-D position, which projects onto the drawn object.
    from wh0_jax.data import read_episodes_meta

    episodes = {sp: read_episodes_meta(out, sp) for sp in ("train", "eval")}
    for e in episodes["eval"] + episodes["train"][:3]:
        samples = by_id[e["episode_id"]]
        last = max(samples, key=lambda s: s["header"]["t"])
        np.testing.assert_allclose(last["state"][51:54], e["target_xyz"], atol=1e-5)
        k = np.array(e["intrinsics"])
        uv = k @ np.array(e["target_xyz"])
        u, v = (uv[:2] / uv[2]).round().astype(int)
        first = min(samples, key=lambda s: s["header"]["t"])
        img = cv2.imdecode(np.frombuffer(first["image_jpeg"], np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
        from wh0_jax.data.demo import COLOURS

        want = np.array(COLOURS[e["target"][0]])
        patch = img[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2].reshape(-1, 3).astype(int)
        if e["target"][1] != "ring":          # a ring's centre is the table
            assert np.abs(patch - want).sum(1).min() < 90, (e["episode_id"], patch, want)
    # Held-out pairs: eval targets only, never in train.
    train_pairs = {tuple(o[k] for k in ("colour", "shape")) for e in episodes["train"] for o in e["objects"]}
    assert not train_pairs & set(EVAL_PAIRS)
    assert all(tuple(e["target"]) in EVAL_PAIRS for e in episodes["eval"])
    # Deterministic: a second build is byte-identical.
    again = build_demo(str(tmp_path / "again"), seed=3, image_size=64, counts=COUNTS)
    for sh in m["splits"]["train"]:
        assert open(os.path.join(out, sh["path"]), "rb").read() == open(os.path.join(again, sh["path"]), "rb").read()


def test_demo_layout_default_and_knobs(monkeypatch):
    """The default layout (two colours at two slots 48 cm apart, 30% of training scenes with the named object
    alone) and the knobs that change it (here back to three objects of six colours at three slots)."""
    from wh0_jax.data import demo

    def scenes(n=60):
        out = {"train": [], "eval": []}
        for split in out:
            for i in range(n):
                ep, _ = demo.make_demo_episode(0, split, "wmh", i, 64)
                objs = ep["meta"]["objects"]
                assert ep["meta"]["target"][0] in ep["instruction"]
                assert any(np.allclose(o["xyz"], ep["meta"]["target_xyz"]) for o in objs)
                assert len({o["colour"] for o in objs}) == len(objs)
                # camera x is the table's: every object stands at a slot
                assert all(min(abs(o["xyz"][0] - x) for x in demo.SLOT_X) <= demo.SLOT_JITTER for o in objs)
                out[split].append(objs)
        return out

    got = scenes()
    assert {o["colour"] for objs in got["train"] + got["eval"] for o in objs} == {"red", "blue"}
    assert {len(o) for o in got["eval"]} == {2}                          # eval scenes always have the distractor
    alone = [len(o) for o in got["train"]].count(1)
    assert 8 <= alone <= 28 and alone % 2 == 0   # about 30%; a scene's two variants share its layout
    assert {"red", "blue", "cube", "ball"} <= set(demo.vocabulary()) and "green" not in demo.vocabulary()

    monkeypatch.setattr(demo, "SCENE_COLOURS", tuple(demo.COLOURS))
    monkeypatch.setattr(demo, "EVAL_PAIRS", (("red", "cube"), ("green", "cone"), ("blue", "bar")))
    monkeypatch.setattr(demo, "NUM_OBJECTS", 3)
    monkeypatch.setattr(demo, "SCENE_VARIANTS", 3)
    monkeypatch.setattr(demo, "SLOT_X", (-0.15, 0.0, 0.15))
    monkeypatch.setattr(demo, "SINGLE_SHARE", 0.0)
    got = scenes(30)
    assert {len(o) for o in got["train"] + got["eval"]} == {3}
    assert len({o["colour"] for objs in got["train"] for o in objs}) == 6
    assert "green" in demo.vocabulary()


def _write_folder(root, index, size=(96, 128), source="wmh", axis_angle=True):
    """A plain episode folder from a demo episode: JPEG frames (non-square), meta.json, annotations.npz."""
    ep, render = make_demo_episode(0, "train", "wmh", index, 128)
    folder = os.path.join(root, f"ep{index}")
    os.makedirs(os.path.join(folder, "frames"))
    h, w = size
    for t in range(ep["extrinsics"].shape[0]):
        img = cv2.resize(render(t), (w, w))[(w - h) // 2:(w - h) // 2 + h]   # crop rows: a wider image
        cv2.imwrite(os.path.join(folder, "frames", f"{t:06d}.jpg"), img[..., ::-1])
    k = ep["intrinsics"] * [[w / 128], [w / 128], [1]]
    k[1, 2] -= (w - h) / 2
    arrays = {"right_transl": ep["right_transl"], "extrinsics": ep["extrinsics"], "right_betas": np.zeros(10)}
    if axis_angle:
        arrays["right_rot"] = axis_angle_from_matrix(ep["right_rot"])
        arrays["right_pose"] = axis_angle_from_matrix(ep["right_pose"]).reshape(-1, 45)
    else:
        arrays["right_rot"], arrays["right_pose"] = ep["right_rot"], ep["right_pose"]
    np.savez(os.path.join(folder, "annotations.npz"), **arrays)
    with open(os.path.join(folder, "meta.json"), "w") as f:
        json.dump({"instruction": ep["instruction"], "intrinsics": k.tolist(), "source": source}, f)
    return ep, folder


def test_convert_folders_then_load(tmp_path):
    root = str(tmp_path / "in")
    eps = [_write_folder(root, i)[0] for i in range(3)]
    out = str(tmp_path / "ds")
    convert([root], out, source="wmh", image_size=32, shard_size=30)
    m = read_manifest(out)
    assert m["counts"]["train"] == {"wmh": 72} and len(m["splits"]["train"]) == 3   # 30 + 30 + 12
    got = {(s["header"]["episode_id"], s["header"]["t"]): s for _, s in iter_samples(out)}
    s = got[("ep1", 5)]
    ref = make_sample(eps[1], 5)
    np.testing.assert_allclose(s["actions"], ref["actions"], atol=1e-5)   # axis-angle round trip
    f = eps[1]["intrinsics"][0, 0]                                        # 128 px wide: same focal length
    np.testing.assert_allclose(s["fov"], [2 * np.arctan(48 / f)] * 2, rtol=1e-5)   # centre 96 x 96 crop
    st = read_stats(os.path.join(out, "stats.json"))
    assert np.all(st["action_std"][51:102] > 0)
    # Extend with teleop episodes (robot frames, MANO arrays given directly), then load with the Wh0 mixture.
    root2 = str(tmp_path / "teleop")
    for i in range(3, 5):
        _write_folder(root2, i, source="teleop", axis_angle=False)
    convert([root2], out, source="teleop", image_size=32)
    m = read_manifest(out)
    assert m["counts"]["train"] == {"wmh": 72, "teleop": 48}
    cfg = _cfg(out, mixture=registry.MIXTURES["robot_only"])
    b = next(make_loader(cfg))
    assert b["image"].shape == (4, 28, 28, 3) and b["tokens"].shape == (4, 8)
    # stats from WM-H only: unchanged by adding teleop
    np.testing.assert_allclose(read_stats(os.path.join(out, "stats.json"))["action_mean"], st["action_mean"])


def test_convert_rejects_nan_and_missing_fields(tmp_path):
    root = str(tmp_path / "in")
    _, folder = _write_folder(root, 0)
    z = dict(np.load(os.path.join(folder, "annotations.npz")))
    z["right_transl"][4, 2] = np.inf
    np.savez(os.path.join(folder, "annotations.npz"), **z)
    with pytest.raises(ValueError, match="episode ep0: field 'right_transl' has NaN or inf"):
        convert([root], str(tmp_path / "ds"), source="wmh", image_size=32)
    del z["right_pose"]
    np.savez(os.path.join(folder, "annotations.npz"), **z)
    with pytest.raises(KeyError, match="annotations.npz: missing field 'right_pose'"):
        convert([root], str(tmp_path / "ds"), source="wmh", image_size=32)
    assert not os.path.exists(os.path.join(tmp_path, "ds", "manifest.json"))


@pytest.mark.parametrize("version", ["v2.0", "v2.1"])
def test_convert_lerobot_v2(tmp_path, version):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    ep, render = make_demo_episode(0, "train", "teleop", 0, 64)
    root = tmp_path / "lerobot"
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    vdir = root / "videos" / "chunk-000" / "observation.images.head"
    vdir.mkdir(parents=True)
    n = ep["extrinsics"].shape[0]
    info = {"codebase_version": version, "total_episodes": 1, "chunks_size": 1000, "fps": 30,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
            "features": {"observation.images.head": {"dtype": "video", "shape": [64, 64, 3],
                                                     "names": ["height", "width", "channel"]}}}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": ep["instruction"]}) + "\n")
    (root / "meta" / "episodes.jsonl").write_text(json.dumps({"episode_index": 0, "tasks": [ep["instruction"]],
                                                              "length": n}) + "\n")
    table = pa.table({"wrist_pos": [list(x) for x in ep["right_transl"]],
                      "wrist_rotvec": [list(x) for x in axis_angle_from_matrix(ep["right_rot"])],
                      "mano_pose": [list(x) for x in axis_angle_from_matrix(ep["right_pose"]).reshape(n, 45)],
                      "extrinsics": [list(x) for x in ep["extrinsics"].reshape(n, 16)],
                      "timestamp": [t / 30 for t in range(n)], "frame_index": list(range(n)),
                      "episode_index": [0] * n, "index": list(range(n)), "task_index": [0] * n})
    pq.write_table(table, root / "data" / "chunk-000" / "episode_000000.parquet")
    writer = cv2.VideoWriter(str(vdir / "episode_000000.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (64, 64))
    for t in range(n):
        writer.write(render(t)[..., ::-1])
    writer.release()
    out = str(tmp_path / "ds")
    stats = str(tmp_path / "stats.json")
    from wh0_jax.data.stats import identity_stats, write_stats

    write_stats(stats, identity_stats())
    convert([str(root)], out, source="teleop", fmt="lerobot", image_size=32, stats=stats,
            lerobot={"columns": {"right_transl": "wrist_pos", "right_rot": "wrist_rotvec",
                                 "right_pose": "mano_pose"}, "meta": {"intrinsics": ep["intrinsics"].tolist()}})
    samples = {s["header"]["t"]: s for _, s in iter_samples(out)}
    assert len(samples) == n and samples[0]["header"]["instruction"] == ep["instruction"]
    np.testing.assert_allclose(samples[7]["actions"], make_sample(ep, 7)["actions"], atol=1e-5)


def test_stats_command_reads_no_images(tmp_path, monkeypatch):
    out = build_demo(str(tmp_path / "demo"), seed=1, image_size=32, counts={"train": {"wmh": 2, "teleop": 1}})
    before = read_stats(os.path.join(out, "stats.json"))
    monkeypatch.setattr(cv2, "imdecode", lambda *a, **k: (_ for _ in ()).throw(AssertionError("decoded")))
    stats, counts = compute_dataset_stats(out, out=str(tmp_path / "s.json"))
    assert counts["action"]["right"] == 2 * 23                      # one valid step per frame but the last
    for k in stats:
        np.testing.assert_allclose(stats[k], before[k], rtol=1e-6, atol=1e-9)


def test_cli_demo_stats_inspect(tmp_path):
    from wh0_jax.data import cli

    out = str(tmp_path / "ds")
    root = str(tmp_path / "in")
    for i in range(2):
        _write_folder(root, i)
    assert cli.main(["convert-wmh", root, "--out", out, "--image-size", "32"]) == 0
    assert cli.main(["stats", out, "--out", str(tmp_path / "s.json")]) == 0
    assert read_stats(str(tmp_path / "s.json"))["action_std"][51] > 0
    assert cli.main(["inspect", out, "--out", str(tmp_path / "insp"), "--num", "4"]) == 0
    report = json.load(open(tmp_path / "insp" / "report.json"))
    assert report["samples"] == 48 and report["counts"] == {"wmh": 48}   # 2 episodes of 24 frames
    sheet = cv2.imread(str(tmp_path / "insp" / "contact_sheet.png"))
    assert sheet is not None and sheet.shape[0] >= 192
    assert cv2.imread(str(tmp_path / "insp" / "histograms.png")) is not None


def test_convert_teleop_retargets_inspire_joint_angles(tmp_path):
    from wh0_jax.data.readers import read_folder_episode
    from wh0_jax.retarget import inspire_to_mano, limits

    root = str(tmp_path / "teleop")
    _, folder = _write_folder(root, 0, source="teleop")
    z = dict(np.load(os.path.join(folder, "annotations.npz")))
    del z["right_pose"]
    t = z["right_transl"].shape[0]
    lo, hi = (np.asarray(x, np.float64) for x in limits())
    q = lo + (hi - lo) * np.linspace(0.1, 0.9, t)[:, None]
    z["right_inspire_q"] = q
    np.savez(os.path.join(folder, "annotations.npz"), **z)
    ep = read_folder_episode(folder, source="teleop")[0]
    want = np.asarray(inspire_to_mano(q.astype(np.float32), hand="right"))[:, 3:].reshape(t, 15, 3)
    from wh0_jax.data.geometry import axis_angle_from_matrix

    got = axis_angle_from_matrix(ep["right_pose"])  # episodes hold rotation matrices [T, 15, 3, 3]
    np.testing.assert_allclose(got, want, atol=1e-4)
    # Fingers closing over the episode: the retargeted MANO pose changes frame to frame.
    assert np.abs(got[-1] - got[0]).max() > 0.3
    z["right_inspire_q"] = q[:, :4]
    np.savez(os.path.join(folder, "annotations.npz"), **z)
    with pytest.raises(ValueError, match="right_inspire_q.*shape"):
        read_folder_episode(folder, source="teleop")
