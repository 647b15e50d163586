"""What a benchmark ran on, for its metrics.json."""

from __future__ import annotations

import os
import platform

import jax


def device_description() -> str:
    """e.g. 'cpu (2 cores, x86_64)' or 'gpu: NVIDIA H100 80GB HBM3 x1'."""
    devices = jax.devices()
    device = devices[0]
    if device.platform == "cpu":
        return f"cpu ({os.cpu_count()} cores, {platform.machine()})"
    return f"{device.platform}: {device.device_kind} x{len(devices)}"
