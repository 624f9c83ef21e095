"""What every benchmark records beside its figures: the commit and the device."""
from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def device() -> str:
    import jax

    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"CPU, {os.cpu_count()} cores ({platform.processor() or platform.machine()})"
    return f"{d.platform.upper()}: {getattr(d, 'device_kind', str(d))}"
