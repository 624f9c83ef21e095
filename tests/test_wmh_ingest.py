"""Ingest of generated episodes: quality filters with reasons, the episode folder, and shards read back."""
import json

import cv2
import numpy as np
import pytest

from wh0_jax.data import episode as episode_lib
from wh0_jax.data import records, wmh_cli, wmh_ea, wmh_editing, wmh_ingest, wmh_manifest

T, H, W = 40, 96, 128
K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])


def _hand(t=T, seed=0):
    """A smooth synthetic reconstruction: wrist 0.4-0.5 m deep moving ~0.3 m/s, slowly turning, fingers curling."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, t)
    transl = np.stack([0.05 * np.sin(3 * s), -0.1 + 0.2 * s, 0.5 - 0.1 * s], 1)
    orient = np.stack([0.3 * s, 0.1 + 0 * s, -0.2 * s], 1)
    pose = (0.4 * s[:, None] * np.ones((1, 45)) + 0.01 * rng.normal(size=(1, 45)))
    return {"valid": np.ones(t, bool), "transl": transl, "global_orient": orient, "hand_pose": pose,
            "betas": 0.1 * rng.normal(size=(10,))}


def _write_generated(root, eid, right=None, left=None, frames=T, meta=None):
    d = root / eid
    d.mkdir(parents=True)
    vw = cv2.VideoWriter(str(d / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 16, (W, H))
    for t in range(frames):
        img = np.zeros((H, W, 3), np.uint8)
        cv2.circle(img, (10 + 2 * t, 50), 8, (40, 200, 240), -1)
        vw.write(img)
    vw.release()
    arrays = {"intrinsics": K}
    for name, hand in (("right", right), ("left", left)):
        if hand is not None:
            arrays.update({f"{name}_{k}": v for k, v in hand.items()})
    np.savez(d / "hands.npz", **arrays)
    if meta is not None:
        (d / "meta.json").write_text(json.dumps(meta))
    return d


def _cases(root):
    good = _hand()
    _write_generated(root, "wmh_000000", right=good)
    gappy = _hand()
    gappy["valid"][[5, 6, 30]] = False
    left = _hand(seed=1)
    left["transl"][12] = np.nan
    _write_generated(root, "wmh_000001", right=gappy, left=left)   # kept: small gaps, bad other hand removed
    missing = _hand()
    missing["valid"][::3] = False
    _write_generated(root, "wmh_000002", right=missing)           # dropped: 35% missing
    jump = _hand()
    jump["transl"][20:] += np.array([0.4, 0.0, 0.0])
    _write_generated(root, "wmh_000003", right=jump)              # dropped: 0.4 m in 1/16 s
    run = _hand()
    run["valid"][10:21] = False
    _write_generated(root, "wmh_000004", right=run)               # dropped: 11 missing in a row (27%, limit 8)
    _write_generated(root, "wmh_000005", right=_hand(t=T - 1))    # dropped: frame-count mismatch
    _write_generated(root, "wmh_000006", left=_hand())            # dropped: acting hand (right) absent
    (root / "wmh_000007").mkdir()                                 # dropped: no files


def _manifest(path, ids):
    entries = wmh_manifest.plan_episodes(
        [{"id": i, "text": f"pick the red mug {i}", "noun": "mug", "adjective": "red"} for i in range(len(ids))],
        [("desk.png", (H, W))], seed=3, guide=wmh_editing.GuideConfig(area_fraction=0.02))
    wmh_manifest.write_manifest(path, entries)
    return entries


def test_filters_keep_clean_episodes_and_report_every_drop(tmp_path):
    gen, out = tmp_path / "gen", tmp_path / "out"
    _cases(gen)
    _manifest(tmp_path / "manifest.jsonl", range(8))
    rep = wmh_ingest.ingest_generated(gen, out, manifest=tmp_path / "manifest.jsonl")
    by = {r["episode_id"]: r for r in rep["episodes"]}
    assert [e for e, r in by.items() if r["kept"]] == ["wmh_000000", "wmh_000001"]
    assert rep["kept"] == 2 and rep["dropped"] == 6
    assert "missing in 14/40 frames" in by["wmh_000002"]["reasons"][0]
    assert any("wrist jump" in r and "19->20" in r for r in by["wmh_000003"]["reasons"])
    assert any("missing for 11 consecutive frames (10-20" in r for r in by["wmh_000004"]["reasons"])
    assert any("frame count mismatch: video has 40, reconstruction 39" in r for r in by["wmh_000005"]["reasons"])
    assert by["wmh_000006"]["reasons"] == ["acting hand right: not in the reconstruction"]
    assert by["wmh_000007"]["reasons"] == ["missing video.*, hands.npz"]
    assert any("other hand left removed: NaN or inf in 1 detected frames (first [12])" in w
               for w in by["wmh_000001"]["warnings"])
    assert sorted(p.name for p in out.iterdir()) == ["wmh_000000", "wmh_000001"]  # no temp folders left


def test_ingested_folder_round_trips_and_masks_undetected_frames(tmp_path):
    gen, out = tmp_path / "gen", tmp_path / "out"
    _cases(gen)
    entries = _manifest(tmp_path / "manifest.jsonl", range(8))
    wmh_ingest.ingest_generated(gen, out, manifest=tmp_path / "manifest.jsonl")
    ep, frames = wmh_ingest.read_episode_folder(out / "wmh_000001")
    assert len(frames) == T and frames[0].shape == (H, W, 3)
    assert ep["instruction"] == entries[1]["instruction"] and ep["source"] == "wmh"
    assert ep["meta"]["job"]["seed"] == entries[1]["seed"] and ep["meta"]["job"]["models"]["vlm"] == "Qwen3-VL"
    np.testing.assert_array_equal(np.flatnonzero(~ep["right_kept"]), [5, 6, 30])
    assert not ep["left_kept"].any()  # the other hand had a NaN: removed, not half kept
    src = _hand()
    from wh0_jax.data.geometry import matrix_from_axis_angle
    np.testing.assert_allclose(ep["right_transl"][0], src["transl"][0])
    np.testing.assert_allclose(ep["right_rot"][7], matrix_from_axis_angle(src["global_orient"][7]), atol=1e-12)
    np.testing.assert_allclose(ep["right_pose"][7], matrix_from_axis_angle(src["hand_pose"][7].reshape(15, 3)),
                               atol=1e-12)
    np.testing.assert_allclose(ep["intrinsics"], K)
    # the masked frames give masked steps in the training sample (frame 4 -> 5 is not an action)
    s = episode_lib.make_sample(ep, 3)
    valid = s["action_mask"][:, 51]
    assert valid[0] == 1 and valid[1] == 0 and valid[2] == 0 and valid[3] == 0 and valid[4] == 1


def test_jpeg_frames_layout(tmp_path):
    gen, out = tmp_path / "gen", tmp_path / "out"
    _write_generated(gen, "e0", right=_hand(), meta={"instruction": "grasp the blue cup", "hand": "right",
                                                     "fps": 16})
    rep = wmh_ingest.ingest_generated(gen, out, frames_as="jpeg")
    assert rep["kept"] == 1
    assert len(list((out / "e0" / "frames").glob("*.jpg"))) == T and not (out / "e0" / "video.mp4").exists()
    ep, frames = wmh_ingest.read_episode_folder(out / "e0")
    assert ep["instruction"] == "grasp the blue cup" and len(frames) == T


def test_ingested_episode_converts_to_shards_that_read_back(tmp_path):
    gen, out = tmp_path / "gen", tmp_path / "out"
    _write_generated(gen, "wmh_000000", right=_hand(), meta={"instruction": "pick the red mug"})
    wmh_ingest.ingest_generated(gen, out)
    ep, frames = wmh_ingest.read_episode_folder(out / "wmh_000000")
    writer = records.ShardWriter(str(tmp_path / "shards"), "train", "wmh", shard_size=16)
    expected = []
    for t in range(episode_lib.num_frames(ep)):
        s = episode_lib.make_sample(ep, t)
        ok, jpg = cv2.imencode(".jpg", cv2.resize(frames[t], (224, 224)))
        writer.write(records.encode_sample(s, jpg.tobytes(), episode_id=ep["episode_id"], t=t, source="wmh",
                                           instruction=ep["instruction"]), ep["episode_id"])
        expected.append(s)
    shards = writer.close()
    assert [sh["count"] for sh in shards] == [16, 16, 8]
    got = []
    for sh in shards:
        reader = records.open_reader(str(tmp_path / "shards" / sh["path"]))
        got += [records.decode_sample(r, sh["path"]) for r in reader.read(list(range(sh["count"])))]
    assert len(got) == T
    for t in (0, 17, T - 1):
        for k in ("state", "state_mask", "actions", "action_mask", "fov"):
            np.testing.assert_allclose(got[t][k], expected[t][k], atol=1e-6)
        assert got[t]["header"]["instruction"] == "pick the red mug"
        assert cv2.imdecode(np.frombuffer(got[t]["image_jpeg"], np.uint8), cv2.IMREAD_COLOR).shape == (224, 224, 3)
    assert expected[5]["action_mask"][:, 51:102].any() and not expected[5]["action_mask"][:, :51].any()


def _folders_to_dataset(ep_dirs, out, image_size):
    """What `wh0 data convert-wmh` does with episode folders: shards per source, stats, tokenizer, manifest."""
    from wh0_jax.data.stats import StatsAccumulator, write_stats
    from wh0_jax.tokenizer import build_word_tokenizer
    writers = {s: records.ShardWriter(str(out), "train", s, shard_size=32) for s in ("wmh", "wmh_ea")}
    acc, words = StatsAccumulator(), set()
    for d in ep_dirs:
        ep, frames = wmh_ingest.read_episode_folder(d)
        words.update(ep["instruction"].split())
        for t in sorted(frames):
            s = episode_lib.make_sample(ep, t)
            if ep["source"] == "wmh":
                acc.add(s)
            _, jpg = cv2.imencode(".jpg", cv2.resize(frames[t], (image_size, image_size)))
            writers[ep["source"]].write(records.encode_sample(s, jpg.tobytes(), episode_id=ep["episode_id"], t=t,
                                                              source=ep["source"], instruction=ep["instruction"]),
                                        ep["episode_id"])
    write_stats(str(out / "stats.json"), acc.result())
    build_word_tokenizer(sorted(words), str(out / "tokenizer"))
    records.write_manifest(str(out), {"train": [sh for w in writers.values() for sh in w.close()]},
                           image_size=image_size, stats="stats.json", tokenizer="tokenizer")


def _robot_frames(ingested, edited, cfg):
    """Stand-in for the robot-hand editor: the EA frames of an ingested episode, colour-inverted."""
    jobs = wmh_ea.export_ea_frames(ingested / "video.mp4", edited, cfg)
    for j in jobs:
        img = cv2.imread(str(edited / j["file"]))
        cv2.imwrite(str(edited / j["file"]), 255 - img)
    return jobs


def test_ea_episode_keeps_the_annotations_on_the_edited_frames(tmp_path):
    gen, out = tmp_path / "gen", tmp_path / "out"
    _write_generated(gen, "wmh_000000", right=_hand(), meta={"instruction": "pick the red mug"})
    wmh_ingest.ingest_generated(gen, out)
    cfg = wmh_ea.EAConfig(interval=8, offset=4)
    _robot_frames(out / "wmh_000000", tmp_path / "edited", cfg)
    folder, entry = wmh_ingest.ingest_ea(out / "wmh_000000", tmp_path / "edited", tmp_path / "ea", cfg)
    assert entry["kept"] and folder.name == "wmh_000000_ea"
    ea, frames = wmh_ingest.read_episode_folder(folder)
    wmh, wframes = wmh_ingest.read_episode_folder(out / "wmh_000000")
    assert ea["source"] == "wmh_ea" and sorted(frames) == [4, 12, 20, 28, 36]
    assert ea["meta"]["wmh_episode"] == "wmh_000000"
    for k in ("right_transl", "right_rot", "right_pose", "right_kept", "intrinsics"):
        np.testing.assert_array_equal(ea[k], wmh[k])
    assert abs(float(frames[12].mean()) - (255 - float(wframes[12].mean()))) < 3  # the edited pixels
    # a wrong selection is refused with what is missing
    (tmp_path / "edited" / "frame_000020.jpg").unlink()
    none, bad = wmh_ingest.ingest_ea(out / "wmh_000000", tmp_path / "edited", tmp_path / "ea2", cfg)
    assert none is None and "missing [20]" in bad["reasons"][0]


def test_ingested_episodes_feed_the_training_loader(tmp_path):
    import dataclasses
    from wh0_jax.configs import registry
    from wh0_jax.data import make_loader
    gen, out = tmp_path / "gen", tmp_path / "out"
    _cases(gen)
    _manifest(tmp_path / "manifest.jsonl", range(8))
    rep = wmh_ingest.ingest_generated(gen, out, manifest=tmp_path / "manifest.jsonl")
    _robot_frames(out / "wmh_000000", tmp_path / "edited", wmh_ea.EAConfig())
    ea_dir, _ = wmh_ingest.ingest_ea(out / "wmh_000000", tmp_path / "edited", tmp_path / "ea")
    cfg = registry.get("tiny")
    size = cfg.policy.backbone.image_size
    _folders_to_dataset([out / r["episode_id"] for r in rep["episodes"] if r["kept"]] + [ea_dir], tmp_path / "ds",
                        size)
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=str(tmp_path / "ds"),
                                                            mixture=(("wmh", 0.75), ("wmh_ea", 0.25)),
                                                            num_workers=0))
    loader = make_loader(cfg)
    batches = [next(loader) for _ in range(4)]
    loader.close()
    b = batches[0]
    n = cfg.data.batch_size
    assert b["image"].shape == (n, size, size, 3) and b["actions"].shape == (n, cfg.policy.chunk, 192)
    src = np.concatenate([x["source"] for x in batches])
    assert np.sum(src == 1) == len(src) // 4 and np.sum(src == 0) == len(src) - len(src) // 4
    assert b["token_mask"].any(axis=1).all() and np.isfinite(b["actions"]).all()
    assert b["action_mask"][:, :, 51:102].any()
    assert not b["state_mask"][:, :51].any()  # left hand: absent in ep 0, removed in ep 1


def test_cli_ingest_writes_the_report(tmp_path, capsys):
    gen, out = tmp_path / "gen", tmp_path / "out"
    _cases(gen)
    _manifest(tmp_path / "m.jsonl", range(8))
    assert wmh_cli.main(["ingest", "--generated", str(gen), "--out", str(out), "--manifest",
                         str(tmp_path / "m.jsonl")]) == 0
    rep = json.loads((out / "ingest_report.json").read_text())
    assert rep["kept"] == 2 and len(rep["episodes"]) == 8
    assert "dropped wmh_000003: acting hand right: wrist jump" in capsys.readouterr().out


def test_bad_reconstruction_file_names_the_field(tmp_path):
    h = _hand()
    h.pop("hand_pose")
    d = _write_generated(tmp_path, "e", right=h)
    with pytest.raises(KeyError, match=r"hands.npz: hand 'right' has .* but no 'right_hand_pose'"):
        wmh_ingest.read_reconstruction(d / "hands.npz")


def test_ingested_folders_convert_with_the_data_pipeline(tmp_path):
    convert = pytest.importorskip("wh0_jax.data.convert", reason="the folder converter (wh0 data convert-wmh) "
                                                                 "is not in this tree yet").convert
    import dataclasses
    from wh0_jax.configs import registry
    from wh0_jax.data import make_loader
    gen, out = tmp_path / "gen", tmp_path / "out"
    _cases(gen)
    _manifest(tmp_path / "manifest.jsonl", range(8))
    rep = wmh_ingest.ingest_generated(gen, out, manifest=tmp_path / "manifest.jsonl")
    cfg = registry.get("tiny")
    size = cfg.policy.backbone.image_size
    kept = [str(out / r["episode_id"]) for r in rep["episodes"] if r["kept"]]
    convert(kept, str(tmp_path / "ds"), source="wmh", fmt="folder", split="train", image_size=size)
    m = records.read_manifest(str(tmp_path / "ds"))
    assert m["counts"]["train"]["wmh"] == len(kept) * T
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=str(tmp_path / "ds"),
                                                            mixture=(("wmh", 1.0),), num_workers=0))
    loader = make_loader(cfg)
    b = next(loader)
    loader.close()
    assert b["image"].shape[1:] == (size, size, 3) and np.all(b["source"] == 0)
    assert b["action_mask"][:, :, 51:102].any() and not b["state_mask"][:, :51].any()
