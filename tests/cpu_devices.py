"""Test helper: the environment of a subprocess that needs several CPU devices."""
from __future__ import annotations

import os


def env_with_cpu_devices(n: int) -> dict:
    """os.environ with jax on the CPU as `n` devices. The suite's XLA_FLAGS (see conftest.py) stay: only the device
    count is added."""
    flags = (os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}").strip()
    return {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
