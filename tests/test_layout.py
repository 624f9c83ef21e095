"""The package's rooms: the core library (`wh0_jax`) imports no pipeline (data, train, infer, retarget) nor the
run configs, and the GPU kernels (`wh0_jax.kernels`) import none of the model modules that call them."""
from __future__ import annotations

import json
import os
import pkgutil
import subprocess
import sys

import wh0_jax
import wh0_jax.kernels

PIPELINES = ("wh0_jax.data", "wh0_jax.train", "wh0_jax.infer", "wh0_jax.retarget", "wh0_jax.configs")


def _modules(pkg) -> list[str]:
    return [f"{pkg.__name__}.{m.name}" for m in pkgutil.iter_modules(pkg.__path__) if not m.ispkg]


def _imported_after(modules: list[str]) -> list[str]:
    """The wh0_jax modules a fresh interpreter holds after importing `modules`."""
    code = ("import importlib, json, sys\n"
            f"for m in {modules!r}: importlib.import_module(m)\n"
            "print(json.dumps(sorted(k for k in sys.modules if k == 'wh0_jax' or k.startswith('wh0_jax.'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_core_modules_import_no_pipeline():
    core = _modules(wh0_jax) + _modules(wh0_jax.kernels)
    assert {"wh0_jax.policy", "wh0_jax.dit", "wh0_jax.remat", "wh0_jax.kernels.dit_block"} <= set(core), core
    loaded = _imported_after(core)
    bad = [m for m in loaded if m.startswith(PIPELINES)]
    assert not bad, f"importing the core package loads pipeline modules: {bad}"


def test_kernels_import_no_model_module():
    loaded = _imported_after(_modules(wh0_jax.kernels))
    assert [m for m in loaded if not m.startswith("wh0_jax.kernels")] == ["wh0_jax"], loaded
