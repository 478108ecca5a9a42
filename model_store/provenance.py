"""Benchmark result files: the machine and time stamp every ``bench/results/*.json`` records.

Torch-free and stdlib-only, so the simulator, the model side and the service share it."""

from __future__ import annotations

import datetime as _dt
import os
import platform
from pathlib import Path

__all__ = ["host_text", "idle_kind", "machine_info", "timestamp"]


def machine_info() -> dict:
    """Cores (usable by this process), CPU model, Python, platform, 1-min load average and how
    the host idles its vCPUs (``idle``, see `idle_kind`)."""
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
            "platform": platform.platform(), "load_average_1m": round(os.getloadavg()[0], 2),
            "idle": idle_kind()}


def idle_kind() -> dict:
    """How this host's idle vCPUs wait: the cpuidle driver and the kernel's haltpoll settings.
    ``halts`` is true where an idle vCPU halts at once (haltpoll with ``guest_halt_poll_ns=0``,
    ), which lengthens the wake-up of every idle thread, so latency tails
    from such a host are not comparable with one whose vCPUs poll."""
    def read(path: str) -> str:
        try:
            return Path(path).read_text().strip()
        except OSError:
            return ""
    driver = read("/sys/devices/system/cpu/cpuidle/current_driver") or None
    cmdline = read("/proc/cmdline").split()
    opts = {k: v for k, _, v in (w.partition("=") for w in cmdline)
            if k.startswith(("cpuidle_haltpoll.", "haltpoll.", "idle"))}
    poll_ns = opts.get("haltpoll.guest_halt_poll_ns")
    if poll_ns is None:
        poll_ns = read("/sys/module/haltpoll/parameters/guest_halt_poll_ns") or None
    halts = driver == "haltpoll" and poll_ns == "0"
    return {"driver": driver, "guest_halt_poll_ns": int(poll_ns) if poll_ns and poll_ns.isdigit()
            else None, "kernel_options": opts, "halts": halts,
            "text": ("idle vCPUs halt at once (haltpoll, guest_halt_poll_ns=0)" if halts else
                     f"idle vCPUs do not halt at once (cpuidle driver {driver or 'none'})")}


def host_text(machine: dict) -> str:
    """``2 cores (Intel(R) Xeon(R) Processor; idle vCPUs halt at once ...)`` for a report."""
    idle = (machine.get("idle") or {}).get("text")
    return f"{machine['cores']} cores ({machine['cpu_model']}{'; ' + idle if idle else ''})"


def timestamp() -> str:
    """Now, UTC, RFC 3339 to the second."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
