"""Benchmark result files: the machine and time stamp every ``bench/results/*.json`` records.

Torch-free and stdlib-only, so the simulator, the model side and the service share it."""

from __future__ import annotations

import datetime as _dt
import os
import platform
import statistics
import time
from pathlib import Path

__all__ = ["host_text", "idle_kind", "machine_info", "python_speed", "timestamp"]

#: the speed probe: samples of a loop of this many integer additions; their median is reported
_SPEED_SAMPLES = 3
_SPEED_ITERATIONS = 1_000_000


def python_speed(samples: int = _SPEED_SAMPLES, iterations: int = _SPEED_ITERATIONS) -> dict:
    """How fast this host runs plain Python now: the milliseconds a loop of a million integer
    additions takes (``loop_ms``: the median of `samples`; ``fastest_ms``, ``slowest_ms``;
    scaled to a million where `iterations` is another count).

    The hosts these benchmarks run on differ several-fold in speed (on 2026-12-24 the fast
    path's solve p99 in the service benchmark was 7-10x that of the host before), and one host
    changes speed by itself: on 2026-12-24 an AMD EPYC vCPU pair ran this loop in 71-80 ms in
    one process and 140-149 ms in the next, seconds apart, on either vCPU, with nothing else
    running; such drift swamped an A/B of two settings run one after the other.  A latency
    figure is comparable only beside this.  It times the interpreter alone: the same host
    also drifted while this figure held steady (the refusals of one overload setting fell
    from 1985 to 21 over six runs at 70-88 ms).  Takes `samples` x ``loop_ms``."""
    if samples < 1 or iterations < 1:
        raise ValueError(f"python_speed: samples and iterations must be >= 1, got {samples}, "
                         f"{iterations}")
    times = []
    for _ in range(samples):
        t0 = time.perf_counter()
        total = 0
        for i in range(iterations):
            total += i
        times.append((time.perf_counter() - t0) * 1e3 * (_SPEED_ITERATIONS / iterations))
    return {"loop_ms": round(statistics.median(times), 1), "fastest_ms": round(min(times), 1),
            "slowest_ms": round(max(times), 1), "samples": samples,
            "what": "ms for a Python loop of a million integer additions (median)"}


def machine_info(speed_before: dict | None = None) -> dict:
    """Cores (usable by this process), CPU model, Python, platform, 1-min load average, how
    the host idles its vCPUs (``idle``, see `idle_kind`) and how fast it runs Python now
    (``speed``, see `python_speed`); `speed_before`: the same probe taken when a long run
    began (``speed_before``), so that a host that drifted during it shows."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    out = {"cores": cores, "cpu_model": cpu, "python": platform.python_version(),
           "platform": platform.platform(), "load_average_1m": round(os.getloadavg()[0], 2),
           "idle": idle_kind(), "speed": python_speed()}
    if speed_before is not None:
        out["speed_before"] = speed_before
    return out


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
    """``2 cores (Intel(R) Xeon(R) Processor; idle vCPUs halt at once ...; a Python loop of a
    million additions 212 ms)`` for a report (``... 250 ms before the run, 212 ms after`` where
    the run recorded both)."""
    idle = (machine.get("idle") or {}).get("text")
    parts = [machine["cpu_model"], *([idle] if idle else [])]
    speed, before = machine.get("speed"), machine.get("speed_before")
    if speed and before:
        parts.append(f"a Python loop of a million additions {before['loop_ms']:g} ms before the "
                     f"run, {speed['loop_ms']:g} ms after")
    elif speed:
        parts.append(f"a Python loop of a million additions {speed['loop_ms']:g} ms")
    return f"{machine['cores']} cores ({'; '.join(parts)})"


def timestamp() -> str:
    """Now, UTC, RFC 3339 to the second."""
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
