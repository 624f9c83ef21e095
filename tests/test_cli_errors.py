"""The `wh0` CLI: the project's own errors are one line on stderr and exit 1; bugs and --debug keep tracebacks."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from wh0_jax import cli, configs
from wh0_jax.errors import Wh0Error, raised_on_purpose


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_resume_with_another_config_is_one_line(tmp_path, capsys):
    out = str(tmp_path / "run")
    configs.save(configs.override(configs.get("tiny"), {"policy.dit.depth": 3}), os.path.join(out, "config.json"))
    rc = cli.main(["train", "--config", "tiny", "--data", str(tmp_path), "--out", out, "--resume", "--quiet"])
    assert rc == 1
    line = _one_line(capsys)
    assert line.startswith("wh0 train: ") and "config.json: the run was made with another config" in line
    assert "policy.dit" in line
    with pytest.raises(Wh0Error, match="another config"):  # --debug: the exception itself
        cli.main(["train", "--config", "tiny", "--data", str(tmp_path), "--out", out, "--resume", "--quiet",
                  "--debug"])


def test_bad_lerobot_folder_is_one_line(tmp_path, capsys):
    pytest.importorskip("pyarrow")
    root = tmp_path / "lerobot"
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10,
                                                        "features": {"state": {"dtype": "float32"}}}))
    rc = cli.main(["data", "convert-teleop", str(root), "--format", "lerobot", "--out", str(tmp_path / "ds")])
    assert rc == 1
    line = _one_line(capsys)
    # A KeyError raised on purpose: its message, without the quotes str(KeyError) adds.
    assert line == f"wh0 data: {root / 'meta' / 'info.json'}: no video feature; pass camera="


def test_missing_dataset_is_one_line_from_a_subprocess(tmp_path):
    r = subprocess.run([sys.executable, "-m", "wh0_jax.cli", "data", "stats", str(tmp_path / "nope")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "no dataset manifest" in lines[0] and str(tmp_path / "nope") in lines[0], r.stderr


def test_a_bug_keeps_its_traceback(tmp_path):
    from wh0_jax.data import records

    # An operation failing inside the project's code (a lookup in a malformed header), not a raise on purpose.
    with pytest.raises(KeyError) as bug:
        records.expand_into({}, {}, *(np.zeros(1) for _ in range(4)))
    assert not raised_on_purpose(bug.value)
    with pytest.raises(FileNotFoundError) as on_purpose:
        records.read_manifest(str(tmp_path))
    assert raised_on_purpose(on_purpose.value)
    assert not raised_on_purpose(AssertionError("x"))
    # Through the CLI: a command whose bug surfaces as an exception is re-raised, traceback and all.
    script = ("import sys\nfrom wh0_jax import cli\nfrom wh0_jax.data import records\n"
              "def main(argv):\n    records.expand_into({}, {}, None, None, None, None)\n"
              "import wh0_jax.configs.cli as c\nc.main = main\nsys.exit(cli.main(['config']))\n")
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "Traceback" in r.stderr and "KeyError: 'hands'" in r.stderr, r.stderr


def test_train_asks_jax_for_most_of_the_gpu_unless_told(monkeypatch):
    """`wh0 train` sets jax's GPU allocator to `GPU_MEM_FRACTION` of the card before jax starts (its default 75 %
    cannot hold the paper configs' batch-64 step on an 80 GB card), and leaves an allocator setting of the
    environment as it is."""
    from wh0_jax.train import cli as train_cli

    assert train_cli.gpu_memory_env({}) == {"XLA_PYTHON_CLIENT_MEM_FRACTION": train_cli.GPU_MEM_FRACTION}
    for key, value in (("XLA_PYTHON_CLIENT_MEM_FRACTION", ".5"), ("XLA_CLIENT_MEM_FRACTION", ".5"),
                       ("XLA_PYTHON_CLIENT_PREALLOCATE", "false"), ("XLA_PYTHON_CLIENT_ALLOCATOR", "platform")):
        assert train_cli.gpu_memory_env({key: value}) == {}
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("XLA_PYTHON_CLIENT_") and k != "XLA_CLIENT_MEM_FRACTION"}
    monkeypatch.setattr(os, "environ", env)
    assert train_cli.main(["--config", "paligemma2_3b_224", "--quiet"]) == 2   # no dataset: stops early
    assert env["XLA_PYTHON_CLIENT_MEM_FRACTION"] == train_cli.GPU_MEM_FRACTION
    env["XLA_PYTHON_CLIENT_MEM_FRACTION"] = ".5"
    assert train_cli.main(["--config", "paligemma2_3b_224", "--quiet"]) == 2
    assert env["XLA_PYTHON_CLIENT_MEM_FRACTION"] == ".5"
