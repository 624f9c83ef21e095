"""The Grain loader on a small demo dataset: layout, determinism, resume, sharding, mixing, bad data."""
import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

from wh0_jax.configs import registry
from wh0_jax.data import BATCH_KEYS, BadRecordError, build_demo, load_stats_for, make_loader, records
from wh0_jax.types import ACTION_DIM, SOURCES, STATE_DIM

COUNTS = {"train": {"wmh": 10, "teleop": 6}, "eval": {"wmh": 3, "teleop": 2}}


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory):
    return build_demo(str(tmp_path_factory.mktemp("demo")), seed=0, image_size=56, counts=COUNTS)


def _cfg(data_dir, **data):
    cfg = registry.get("demo")
    return dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=data_dir, **data))


def _take(loader, n):
    return [next(loader) for _ in range(n)]


def _equal(a, b):
    return all(np.array_equal(x[k], y[k]) for x, y in zip(a, b) for k in BATCH_KEYS)


def test_batch_layout(demo_dir):
    cfg = _cfg(demo_dir)
    b = next(make_loader(cfg))
    s = cfg.policy.backbone.image_size   # 112: stored 56 px images are resized to the model's size
    n, l = cfg.data.batch_size, cfg.data.prompt_len
    expect = {"image": ((n, s, s, 3), np.uint8), "tokens": ((n, l), np.int32), "token_mask": ((n, l), bool),
              "fov": ((n, 2), np.float32), "state": ((n, STATE_DIM), np.float32),
              "state_mask": ((n, STATE_DIM), np.float32), "actions": ((n, 16, ACTION_DIM), np.float32),
              "action_mask": ((n, 16, ACTION_DIM), np.float32), "source": ((n,), np.int32)}
    assert set(b) == set(BATCH_KEYS) == set(expect)
    for k, (shape, dtype) in expect.items():
        assert b[k].shape == shape and b[k].dtype == dtype, k
    assert b["token_mask"][:, 0].all() and np.all(b["tokens"][:, 0] == 2)        # <bos> first, right padded
    assert np.all(np.diff(b["token_mask"].astype(int), axis=1) <= 0)
    assert np.all(b["actions"][b["action_mask"] == 0] == 0)
    assert np.all((b["fov"] > 0.8) & (b["fov"] < 1.4))
    assert set(b["source"].tolist()) <= {SOURCES.index(s) for s in ("wmh", "wmh_ea", "teleop")}
    # normalised: the human data's valid action entries are roughly standard
    m = b["action_mask"] > 0
    assert abs(b["actions"][m].mean()) < 0.5 and 0.3 < b["actions"][m].std() < 3


def test_determinism_and_seed(demo_dir):
    cfg = _cfg(demo_dir)
    a, b = _take(make_loader(cfg), 3), _take(make_loader(cfg), 3)
    assert _equal(a, b)
    c = _take(make_loader(cfg, seed=1), 3)
    assert not np.array_equal(a[0]["image"], c[0]["image"])


def test_resume_equals_uninterrupted_run(demo_dir):
    cfg = _cfg(demo_dir)
    full = _take(make_loader(cfg), 8)
    first = make_loader(cfg)
    _take(first, 3)
    state = json.dumps(first.get_state())          # JSON-serialisable
    resumed = make_loader(cfg)
    resumed.set_state(json.loads(state))
    assert _equal(_take(resumed, 5), full[3:])
    with pytest.raises(ValueError, match="seed"):
        make_loader(cfg, seed=5).set_state(json.loads(state))


def test_workers_give_the_same_batches(demo_dir):
    cfg = _cfg(demo_dir)
    ref = _take(make_loader(cfg), 5)
    loader = make_loader(_cfg(demo_dir, num_workers=2))
    loader.set_state({"step": 2, "seed": cfg.data.seed, "split": "train"})   # resumed, with worker processes
    try:
        got = _take(loader, 3)
    finally:
        loader.close()
    assert _equal(got, ref[2:])


def test_processes_read_disjoint_parts_of_the_global_batch(demo_dir):
    cfg = _cfg(demo_dir)
    whole = _take(make_loader(cfg), 2)
    parts = [_take(make_loader(cfg, process_index=p, process_count=4), 2) for p in range(4)]
    for step in range(2):
        for k in BATCH_KEYS:
            joined = np.concatenate([parts[p][step][k] for p in range(4)])
            np.testing.assert_array_equal(joined, whole[step][k])
    assert parts[0][0]["image"].shape[0] == cfg.data.batch_size // 4
    with pytest.raises(ValueError, match="divisible"):
        make_loader(cfg, process_count=5)


def test_mixture_proportions_and_epoch_coverage(demo_dir):
    cfg = _cfg(demo_dir)   # Wh0 mixture: teleop 0.28, wmh_ea 0.04, wmh 0.68
    loader = make_loader(cfg)
    fn = loader.batch_fn
    steps = 400
    counts = np.zeros(len(SOURCES))
    seen = {}
    for step in range(steps):
        for s, idx in fn.plan(step):
            counts[fn.source_ids[s]] += 1
            seen.setdefault(s, []).append(idx)
    frac = counts / counts.sum()
    for name, w in cfg.data.mixture:
        assert abs(frac[SOURCES.index(name)] - w) < 0.01, (name, frac)
    # Each source's stream walks a permutation per epoch: every sample is drawn floor(K/N) or ceil(K/N) times.
    for s, idxs in seen.items():
        per_sample = np.bincount(idxs, minlength=fn.sources[s].size)
        assert per_sample.max() - per_sample.min() <= 1, fn.sources[s].name
    # and real batches carry the planned sources
    b = next(loader)
    planned = sorted(int(fn.source_ids[s]) for s, _ in fn.plan(0))
    assert sorted(b["source"].tolist()) == planned
    # robot-only ablation mixture
    robot = _cfg(demo_dir, mixture=registry.MIXTURES["robot_only"])
    assert set(next(make_loader(robot))["source"].tolist()) == {SOURCES.index("teleop")}


def test_eval_split_and_stats(demo_dir):
    cfg = _cfg(demo_dir)
    b = next(make_loader(cfg, split="eval"))     # eval has no wmh_ea: the mixture is restricted to present sources
    assert set(b["source"].tolist()) <= {SOURCES.index("wmh"), SOURCES.index("teleop")}
    st = load_stats_for(cfg)
    assert st["action_mean"].shape == (ACTION_DIM,) and st["state_std"].shape == (STATE_DIM,)
    # loader.stats: JSON the trainer saves with checkpoints; read_stats reads it back (float32 precision)
    from wh0_jax.data import read_stats

    p = os.path.join(demo_dir, "..", "saved_stats.json")
    with open(p, "w") as f:
        json.dump(make_loader(cfg).stats, f)
    back = read_stats(p)
    for k in st:
        np.testing.assert_allclose(back[k], st[k], rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="no 'hoi4d' shards"):
        make_loader(_cfg(demo_dir, mixture=registry.MIXTURES["robot_hoi4d"]))


def _rewrite_shard(src_dir, dst_dir, shard_name, bad_index, make_bad):
    """Copies the dataset, rewriting one shard with record `bad_index` replaced by make_bad(raw)."""
    shutil.copytree(src_dir, dst_dir)
    path = os.path.join(dst_dir, shard_name)
    raws = records.open_reader(path).read(list(range(records.open_reader(path).num_records())))
    os.remove(path)
    from array_record.python.array_record_module import ArrayRecordWriter

    w = ArrayRecordWriter(path, records.WRITER_OPTIONS)   # raw writer: ShardWriter refuses malformed records
    for i, r in enumerate(raws):
        w.write(make_bad(r) if i == bad_index else r)
    w.close()
    return path


def _drop_instruction(raw):
    import struct

    n = struct.unpack_from("<I", raw, 4)[0]
    h = json.loads(raw[8:8 + n])
    del h["instruction"]
    hb = json.dumps(h).encode()
    return raw[:4] + struct.pack("<I", len(hb)) + hb + raw[8 + n:]


def _corrupt_jpeg(raw):
    import struct

    n = struct.unpack_from("<I", raw, 4)[0]
    body = bytearray(raw[8 + n:])
    body[:64] = b"\x00" * 64
    return raw[:8 + n] + bytes(body)


@pytest.mark.parametrize("make_bad,match", [(_drop_instruction, "missing field 'instruction'"),
                                            (_corrupt_jpeg, "'image' is not a decodable JPEG"),
                                            (lambda raw: b"garbage", "bad magic")])
def test_bad_record_names_shard_and_index(demo_dir, tmp_path, make_bad, match):
    teleop = [s for s in records.read_manifest(demo_dir)["splits"]["train"] if s["source"] == "teleop"][0]
    bad = 5
    path = _rewrite_shard(demo_dir, str(tmp_path / "ds"), teleop["path"], bad, make_bad)
    cfg = _cfg(str(tmp_path / "ds"), mixture=registry.MIXTURES["robot_only"], batch_size=teleop["count"])
    with pytest.raises(BadRecordError, match=f"{path}: record {bad}: .*{match}"):
        next(make_loader(cfg))   # one batch covers every teleop record
    skip = make_loader(dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, skip_bad_records=True)))
    b = next(skip)
    assert b["image"].shape[0] == teleop["count"] and skip.skipped == 1 and skip.get_state()["skipped"] == 1
