"""Preemption: `wh0 train`, `wh0 data convert-*` and `wh0 export` SIGKILLed at chosen moments, then relaunched
with the same command line, end with what an uninterrupted run ends with.

Each moment is reached deterministically through tests/wh0_held.py (it holds the process there and writes a
marker file); the test then kills it with SIGKILL, as a preempting scheduler would.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

from wh0_jax.train import checkpoint as ckpt

HELD = os.path.join(os.path.dirname(__file__), "wh0_held.py")
ENV = {**os.environ, "JAX_PLATFORMS": "cpu"}


@pytest.fixture(scope="module")
def demo_data(tmp_path_factory):
    from wh0_jax.data import build_demo

    return build_demo(str(tmp_path_factory.mktemp("demo")), image_size=28,
                      counts={"train": {"wmh": 4, "teleop": 2}})


def _train_args(data, out, steps=9, *extra):
    return ["train", "--config", "tiny", "--data", data, "--out", out, "--steps", str(steps), "--set",
            "train.ckpt_every=3", "--set", "train.log_every=1", "--set", "train.keep=2", "--resume", "--quiet",
            *extra]


def _start(args, hold=None, marker=None):
    env = dict(ENV)
    if hold:
        env.update(WH0_TEST_HOLD=hold, WH0_TEST_HOLD_MARKER=marker)
    return subprocess.Popen([sys.executable, HELD, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)


def _finish(proc, timeout=600) -> str:
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out[-4000:]
    return out


def _run(args) -> str:
    return _finish(_start(args))


def _kill_when(proc, ready, timeout=600) -> str:
    """SIGKILLs proc once ready() holds; returns what it printed. Fails if it exits first."""
    t0 = time.time()
    while not ready():
        if proc.poll() is not None:
            raise AssertionError(f"exited ({proc.returncode}) before the moment to kill it:\n"
                                 f"{proc.stdout.read()[-4000:]}")
        assert time.time() - t0 < timeout, "the moment to kill never came"
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    return out


def _kill_held(args, hold, tmp_path) -> str:
    marker = str(tmp_path / f"held-{time.monotonic_ns()}")
    return _kill_when(_start(args, hold, marker), lambda: os.path.exists(marker))


def _assert_same_params(run_a, run_b):
    a, b = ckpt.load_params(run_a)[1], ckpt.load_params(run_b)[1]
    diff = jax.tree.leaves(jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x, np.float64) - y))), a, b))
    assert max(diff) <= 1e-6, max(diff)


def _metric_steps(run_dir):
    return [json.loads(line)["step"] for line in open(os.path.join(run_dir, "metrics.jsonl"))]


def test_sigkill_while_a_checkpoint_is_written_then_relaunch(demo_data, tmp_path):
    """The fast guard of the guarantee: killed while the step-6 save is in flight (step 3 committed, training
    going on), the same command line resumes at step 3 and ends with the uninterrupted run's params."""
    ref, run = str(tmp_path / "ref"), str(tmp_path / "run")
    _kill_held(_train_args(demo_data, run), "orbax:ckpt/6", tmp_path)
    # the uninterrupted run beside the relaunch, both from the compilation cache the victim wrote
    straight = _start(_train_args(demo_data, ref))
    assert ckpt.committed_steps(run) == [3]
    assert os.path.isdir(os.path.join(run, "ckpt", "6.orbax-checkpoint-tmp"))  # half-written, not a checkpoint
    out = _run(_train_args(demo_data, run))
    assert f"resuming {run} at step 3" in out, out
    first = _finish(straight)
    # --resume on a directory that does not exist yet starts the run, saying so on one line.
    assert f"{ref}: no checkpoint to resume from yet; starting at step 0" in first, first
    _assert_same_params(ref, run)
    assert _metric_steps(run) == list(range(1, 10))  # the steps logged past step 3 by the killed process dropped
    assert ckpt.committed_steps(run) == [6, 9] and not os.path.exists(os.path.join(run, "ckpt",
                                                                                   "6.orbax-checkpoint-tmp"))


@pytest.mark.slow
def test_sigkill_at_every_moment_of_a_run(demo_data, tmp_path):
    """One run directory killed in turn: while compiling with its first save in flight, during a step, while a
    later save is in flight, during the params export, and as a finished run relaunched."""
    ref, run = str(tmp_path / "ref"), str(tmp_path / "run")
    straight = _start(_train_args(demo_data, ref))
    args = _train_args(demo_data, run)
    _kill_held(args, "orbax:ckpt/3", tmp_path)  # nothing committed: the relaunch starts at step 0
    assert ckpt.committed_steps(run) == []
    # In the loop between checkpoints: at step 5's batch, once step 3 is committed.
    marker = str(tmp_path / "step5")
    _kill_when(_start(args, "wh0_jax.sharding:global_batch@5", marker),
               lambda: os.path.exists(marker) and ckpt.committed_steps(run) == [3])
    out = _kill_held(args, "orbax:ckpt/9", tmp_path)
    assert f"resuming {run} at step 3" in out, out
    assert ckpt.committed_steps(run) == [3, 6]
    out = _kill_held(args, "orbax:params/9", tmp_path)  # the last checkpoint committed, the export not
    assert ckpt.committed_steps(run) == [6, 9] and ckpt.latest_params_step(run) is None
    out = _run(args)
    assert f"resuming {run} at step 9" in out, out
    _finish(straight)
    _assert_same_params(ref, run)
    assert _metric_steps(run) == list(range(1, 10))
    out = _run(args)  # a finished run relaunched: nothing to do, nothing lost
    assert f"resuming {run} at step 9" in out and "final loss" in out, out
    _assert_same_params(ref, run)


@pytest.mark.slow
def test_sigkill_in_the_pretraining_stage(demo_data, tmp_path):
    """The demo's referring pretraining before the policy: killed in its steps and during its params export,
    the relaunches end with an uninterrupted run's params."""
    stage = ["--set", "pretrain.steps=4", "--set", "pretrain.batch_size=4", "--set", "pretrain.log_every=1"]
    ref, run = str(tmp_path / "ref"), str(tmp_path / "run")
    straight = _start(_train_args(demo_data, ref, 6, *stage))
    args = _train_args(demo_data, run, 6, *stage)
    _kill_held(args, "wh0_jax.train.referring:_batch@3", tmp_path)  # in its steps: the batch of step 3
    _kill_held(args, "orbax:pretrain/params/4", tmp_path)
    assert not os.path.exists(os.path.join(run, "pretrain", "referring.json"))
    out = _run(args)
    assert "referring pretraining of the backbone" in out, out
    _finish(straight)
    _assert_same_params(ref, run)
    _assert_same_params(os.path.join(ref, "pretrain"), os.path.join(run, "pretrain"))


def _dataset_files(d):
    """{relative path: bytes} of a dataset directory (the tokenizer and temp files aside)."""
    out = {}
    for root, _, files in os.walk(d):
        for f in files:
            rel = os.path.relpath(os.path.join(root, f), d)
            if not rel.startswith("tokenizer"):
                out[rel] = open(os.path.join(root, f), "rb").read()
    return out


@pytest.mark.parametrize("hold", ["wh0_jax.data.records:ShardWriter._finish@2",  # a shard written, not the next
                                  "wh0_jax.data.convert:write_stats",          # every shard written
                                  "wh0_jax.data.records:write_manifest"])      # the stats written
def test_sigkill_in_a_conversion(tmp_path, hold):
    """`wh0 data convert-teleop` extending a dataset, killed at a moment: the dataset reads as before it (the old
    manifest), and the same command line then writes what an uninterrupted conversion writes."""
    from test_data_convert import _write_folder

    from wh0_jax.data import records

    wmh, teleop = str(tmp_path / "wmh"), str(tmp_path / "teleop")
    for i in range(2):
        _write_folder(wmh, i)
        _write_folder(teleop, i, source="teleop")
    first = ["data", "convert-wmh", wmh, "--image-size", "32", "--shard-size", "20"]
    second = ["data", "convert-teleop", teleop, "--image-size", "32", "--shard-size", "20"]
    ref, out = str(tmp_path / "ref" / "ds"), str(tmp_path / "out" / "ds")  # one name: stats.json records it
    for d in (ref, out):
        _run(first + ["--out", d])
    before = records.read_manifest(out)
    _run(second + ["--out", ref])
    _kill_held(second + ["--out", out], hold, tmp_path)
    assert records.read_manifest(out) == before
    _run(second + ["--out", out])
    assert records.read_manifest(out) == records.read_manifest(ref)
    a, b = _dataset_files(ref), _dataset_files(out)
    assert sorted(b) == sorted(a) and all(a[k] == b[k] for k in a)


def test_sigkill_in_a_new_conversion_leaves_no_dataset(tmp_path):
    from test_data_convert import _write_folder

    from wh0_jax.data import records

    src = str(tmp_path / "wmh")
    for i in range(2):
        _write_folder(src, i)
    args = ["data", "convert-wmh", src, "--image-size", "32", "--shard-size", "20"]
    out, ref = str(tmp_path / "out" / "ds"), str(tmp_path / "ref" / "ds")
    _kill_held(args + ["--out", out], "wh0_jax.data.records:write_manifest", tmp_path)
    with pytest.raises(FileNotFoundError, match="no dataset manifest"):
        records.read_manifest(out)
    _run(args + ["--out", out])
    _run(args + ["--out", ref])
    assert records.read_manifest(out) == records.read_manifest(ref)
    a, b = _dataset_files(ref), _dataset_files(out)
    assert sorted(b) == sorted(a) and all(a[k] == b[k] for k in a)


@pytest.mark.slow
def test_sigkill_in_an_export(demo_data, tmp_path):
    """`wh0 export` killed with its artifact half-written leaves no artifact; the same command writes it."""
    from wh0_jax.infer import artifact

    run = str(tmp_path / "run")
    _run(_train_args(demo_data, run, 3))
    path = str(tmp_path / "policy.wh0")
    args = ["export", "--run", run, "--out", path, "--platforms", "cpu"]
    _kill_held(args, "wh0_jax.infer.artifact:total_hash", tmp_path)  # the params written, the manifest not
    assert not os.path.exists(path)
    _run(args)
    reader = artifact.Reader(path)
    assert reader.manifest["step"] == 3
