"""A deterministic, resumable loader of random batches (policy.example_batch), for tests and benchmarks.

Batch i depends only on (seed, i): its state is the index, so get_state/set_state behave exactly like the real
loader's. Each process draws its own rows of the global batch.
"""
from __future__ import annotations

import jax
import numpy as np


class SyntheticLoader:
    def __init__(self, cfg, *, seed: int = 0, process_index: int = 0, process_count: int = 1):
        from wh0_jax import policy

        self.cfg, self.seed = cfg, seed
        self.pi, self.pc = process_index, process_count
        self.index = 0
        n = cfg.data.batch_size
        self._make = jax.jit(lambda key: policy.example_batch(cfg.policy, n, key, prompt_len=cfg.data.prompt_len))
        self.stats = None

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        key = jax.random.fold_in(jax.random.PRNGKey(self.seed), self.index)
        self.index += 1
        batch = jax.device_get(self._make(key))
        per = self.cfg.data.batch_size // self.pc
        return {k: np.asarray(v[self.pi * per:(self.pi + 1) * per]) for k, v in batch.items()}

    def get_state(self) -> dict:
        return {"index": self.index, "seed": self.seed}

    def set_state(self, state: dict) -> None:
        if state.get("seed") != self.seed:
            raise ValueError(f"loader state from seed {state.get('seed')}, this loader has seed {self.seed}")
        self.index = int(state["index"])
