"""Benchmark result files: the machine and time stamp every ``bench/results/*.json`` records.

Torch-free and stdlib-only, so the simulator, the model side and the service share it."""

from __future__ import annotations

import datetime as _dt
import os
import platform
from pathlib import Path

__all__ = ["machine_info", "timestamp"]


def machine_info() -> dict:
    """Cores (usable by this process), CPU model, Python, platform and 1-min load average."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cores": cores, "cpu_model": cpu, "python": platform.python_version(),
            "platform": platform.platform(), "load_average_1m": round(os.getloadavg()[0], 2)}


def timestamp() -> str:
    """Now, UTC, RFC 3339 to the second."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
