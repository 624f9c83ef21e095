"""The referring pretraining of the backbone (train/referring.py) and its stage in `wh0 train`."""
import json
import os

import jax
import numpy as np
import pytest

from wh0_jax import configs
from wh0_jax.data import build_demo, read_episodes_meta
from wh0_jax.data.demo import SLOT_X
from wh0_jax.train import checkpoint as ckpt
from wh0_jax.train import referring

COUNTS = {"train": {"wmh": 8, "teleop": 4}, "eval": {"wmh": 4, "teleop": 2}}


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return build_demo(str(tmp_path_factory.mktemp("demo")), image_size=56, counts=COUNTS)


def _cfg(data_dir, **updates):
    return configs.override(configs.get("tiny"), {"data.data_dir": data_dir, **updates})


def test_labels_are_the_named_objects_slot(demo):
    ex = referring.referring_examples(demo, "eval", 28, 8)
    meta = read_episodes_meta(demo, "eval")
    assert len(ex["label"]) == sum(e["frames"] for e in meta)    # every frame of the split
    assert ex["image"].shape[1:] == (28, 28, 3) and ex["image"].dtype == np.uint8
    want = []
    for e in meta:   # shards hold wmh then teleop episodes, each its frames in order
        slot = int(np.argmin([abs(e["target_xyz"][0] - x) for x in SLOT_X]))
        want += [slot] * e["frames"]
    np.testing.assert_array_equal(ex["label"], want)
    assert set(want) == {0, 1}
    # The prompt is the instruction's tokens, identical for equal instructions.
    assert ex["token_mask"].sum(1).min() > 2


def test_non_demo_data_is_a_clear_error(tmp_path, demo):
    m = json.load(open(os.path.join(demo, "manifest.json")))
    m.pop("demo")
    d = tmp_path / "plain"
    d.mkdir()
    json.dump(m, open(d / "manifest.json", "w"))
    with pytest.raises(ValueError, match="no demo layout"):
        referring.referring_examples(str(d), "train", 28, 8)


def test_pretraining_learns_the_slots_and_is_deterministic(tmp_path, demo):
    cfg = _cfg(demo, **{"pretrain.steps": 30, "pretrain.log_every": 15})
    rep = referring.pretrain_backbone(cfg, str(tmp_path / "a"), quiet=True)
    assert rep["steps"] == 30 and rep["classes"] == 2 and len(rep["curve"]) == 2
    assert rep["train_accuracy"] >= 0.8           # 336 frames of 6 scenes: fitted in 30 steps
    assert rep["curve"][-1]["loss"] < 0.6          # from ln 2 = 0.69 at the zero-initialised read-out
    assert referring.done(cfg, str(tmp_path / "a"))
    assert not referring.done(configs.override(cfg, {"pretrain.lr": 1e-3}), str(tmp_path / "a"))
    # The export is a policy params tree a run can start from; the DiT is the untouched random init.
    _, params, _, step = ckpt.load_params(str(tmp_path / "a"))
    assert step == 30 and set(params) == {"backbone", "fov", "cog", "head"}
    from wh0_jax import policy

    fresh = jax.device_get(policy.init(cfg.policy, jax.random.PRNGKey(cfg.train.seed)))
    for a, b in zip(jax.tree.leaves(params["head"]), jax.tree.leaves(fresh["head"])):
        np.testing.assert_array_equal(a, b)
    def moved(part):
        return [np.abs(a - b).max() for a, b in zip(jax.tree.leaves(params["backbone"][part]),
                                                    jax.tree.leaves(fresh["backbone"][part]))]
    assert min(moved("llm")) > 0                   # every decoder leaf trained
    assert cfg.policy.freeze_vision and max(moved("img")) == 0   # a frozen vision tower stays frozen
    again = referring.pretrain_backbone(cfg, str(tmp_path / "b"), quiet=True)
    assert again["curve"] == rep["curve"]


def test_wh0_train_runs_the_stage_and_starts_the_policy_from_it(tmp_path, demo):
    from wh0_jax.cli import main

    run = str(tmp_path / "run")
    args = ["train", "--config", "tiny", "--data", demo, "--out", run, "--quiet", "--set", "pretrain.steps=5"]
    # --resume of a run killed before its first policy checkpoint runs the stages from the start.
    assert main(args + ["--steps", "0", "--resume"]) == 0
    pre = os.path.join(run, "pretrain")
    assert json.load(open(os.path.join(pre, referring.REPORT)))["steps"] == 5
    # With no policy step the run's params are its initial ones: exactly the pretrained export.
    _, got, _, _ = ckpt.load_params(run)
    _, want, _, _ = ckpt.load_params(pre)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(a, b)
    # A second run into another directory with --init-run skips the stage.
    run2 = str(tmp_path / "run2")
    assert main(["train", "--config", "tiny", "--data", demo, "--out", run2, "--quiet", "--set",
                 "pretrain.steps=5", "--steps", "0", "--init-run", pre]) == 0
    assert not os.path.exists(os.path.join(run2, "pretrain"))
