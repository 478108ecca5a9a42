"""Spawn, await and stop a ``koopline serve`` process (the demo, the load test and the
tests all start the service this one way).

    with ServeProcess({"model_version": "v1"}, log_path=Path("serve.log")) as svc:
        svc.wait_ready()
        httpx.get(svc.url + "/schema")

The child gets the current environment (unless ``inherit_env=False``), then ``env``, then
one ``KOOPLINE_<FIELD>`` variable per ``settings`` entry (a :class:`~koopline.service.settings.ServiceSettings`
field name; unknown names are refused here, before anything starts).  Ports not given are
free loopback ports; ``command`` replaces ``python -m koopline serve`` (e.g. an installed
``koopline`` script, run as another user).  :meth:`stop` sends SIGTERM (the service drains, then stops) and
SIGKILL after a grace period.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import httpx

__all__ = ["ServeProcess", "free_port"]


def free_port() -> int:
    """A TCP port free on the loopback interface now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list | tuple):
        return ",".join(str(v) for v in value)
    return str(value)


class ServeProcess:
    """One ``koopline serve`` child process; its log goes to `log_path`."""

    def __init__(self, settings: Mapping[str, object] | None = None, *, log_path: str | Path,
                 env: Mapping[str, str] | None = None, inherit_env: bool = True,
                 cwd: str | Path | None = None, append_log: bool = False,
                 command: list[str] | None = None) -> None:
        from koopline.service.settings import ServiceSettings

        settings = dict(settings or {})
        unknown = sorted(set(settings) - set(ServiceSettings.model_fields))
        if unknown:
            raise ValueError(f"ServeProcess: {unknown} are not ServiceSettings fields")
        settings.setdefault("http_port", free_port())
        settings.setdefault("grpc_port", free_port())
        self.http_port, self.grpc_port = int(settings["http_port"]), int(settings["grpc_port"])
        host = str(settings.get("host", "127.0.0.1"))
        host = "127.0.0.1" if host in ("0.0.0.0", "") else host
        self.url = f"http://{host}:{self.http_port}"
        self.grpc = f"{host}:{self.grpc_port}"
        self.env = {**(os.environ if inherit_env else {}), "PYTHONUNBUFFERED": "1", **(env or {}),
                    **{f"KOOPLINE_{k.upper()}": _env_value(v) for k, v in settings.items()}}
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "a" if append_log else "w")  # noqa: SIM115 - stop()
        try:
            self.proc = subprocess.Popen(
                command or [sys.executable, "-m", "koopline", "serve"], cwd=cwd, env=self.env,
                stdout=self._log, stderr=subprocess.STDOUT)
        except BaseException:
            self._log.close()
            raise

    @property
    def pid(self) -> int:
        return self.proc.pid

    def __enter__(self) -> ServeProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- waiting -----------------------------------------------------------------------
    def _await(self, path: str, ok, timeout: float, what: str) -> float:
        t0 = time.monotonic()
        with httpx.Client(timeout=1.0) as client:
            while time.monotonic() - t0 < timeout:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"koopline serve exited with status "
                                       f"{self.proc.returncode}; {self._tail()}")
                try:
                    if ok(client.get(self.url + path)):
                        return time.monotonic() - t0
                except httpx.TransportError:
                    pass
                time.sleep(0.05)
        raise TimeoutError(f"koopline serve not {what} after {timeout:g} s; {self._tail()}")

    def wait_ready(self, timeout: float = 300.0) -> float:
        """Seconds until ``/readyz`` answers 200 (a first start may compile the solver);
        RuntimeError if the process exits, TimeoutError after `timeout` s."""
        return self._await("/readyz", lambda r: r.status_code == 200, timeout, "ready")

    def wait_listening(self, timeout: float = 30.0) -> float:
        """Seconds until the HTTP server answers at all (``/healthz``)."""
        return self._await("/healthz", lambda r: True, timeout, "listening")

    # --- its log -----------------------------------------------------------------------
    def logs(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def _tail(self, n: int = 4000) -> str:
        return f"its log ({self.log_path}) ends:\n{self.logs()[-n:]}"

    def log_records(self) -> list[dict]:
        """The JSON log lines (anything else in the log is skipped)."""
        out = []
        for line in self.logs().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
        return out

    # --- stopping ----------------------------------------------------------------------
    def stop(self, timeout: float = 20.0) -> int:
        """SIGTERM, SIGKILL after `timeout` s; returns the exit status (idempotent)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode
