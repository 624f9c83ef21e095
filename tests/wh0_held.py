"""Test helper: `python wh0_held.py ARGS...` runs `wh0 ARGS...`, stopping at one chosen moment so that a test can
SIGKILL the process exactly there (tests/test_preempt.py).

WH0_TEST_HOLD names the moment; when it is reached the helper writes the file WH0_TEST_HOLD_MARKER and sleeps:
  orbax:REL       the commit of an Orbax save whose final directory ends with REL (e.g. "ckpt/6", "params/9"): the
                  step's files are written under the temporary name, the rename has not happened, and (for the
                  asynchronous checkpoints) training goes on in the main thread meanwhile
  MODULE:ATTR     the Nth call (ATTR@N, default the first) of a function or method, e.g.
                  "wh0_jax.data.records:ShardWriter._finish@2"; the call is held before it runs
Nothing here ships with the package: it patches this process only.
"""
from __future__ import annotations

import functools
import importlib
import os
import sys
import time


def _hold(what: str) -> None:
    with open(os.environ["WH0_TEST_HOLD_MARKER"], "w") as f:
        f.write(what)
    time.sleep(3600)


def _install(spec: str) -> None:
    kind, _, target = spec.partition(":")
    if kind == "orbax":
        from orbax.checkpoint._src.path import atomicity

        commit = atomicity.on_commit_callback

        async def held_commit(tmp_dir, **kw):
            if str(tmp_dir.get_final()).endswith(target):
                _hold(str(tmp_dir.get()))
            return await commit(tmp_dir, **kw)

        atomicity.on_commit_callback = held_commit
        return
    attr, _, nth = target.partition("@")
    nth = int(nth or 1)
    owner = importlib.import_module(kind)
    *path, name = attr.split(".")
    for p in path:
        owner = getattr(owner, p)
    fn = getattr(owner, name)
    calls = [0]

    @functools.wraps(fn)
    def held(*a, **k):
        calls[0] += 1
        if calls[0] == nth:
            _hold(spec)
        return fn(*a, **k)

    setattr(owner, name, held)


if __name__ == "__main__":
    if os.environ.get("WH0_TEST_HOLD"):
        _install(os.environ["WH0_TEST_HOLD"])
    from wh0_jax.cli import main

    sys.exit(main(sys.argv[1:]))
