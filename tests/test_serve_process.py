"""koopline.serve_process: the one way a serve process is started, awaited and stopped
(the real service runs under it in tests/service and tests/test_packaging.py)."""

from __future__ import annotations

import json
import sys

import pytest

from koopline.serve_process import ServeProcess


def test_settings_become_koopline_variables_and_unknown_names_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"\['http_prot'\] are not ServiceSettings fields"):
        ServeProcess({"http_prot": 1}, log_path=tmp_path / "x.log")
    assert not (tmp_path / "x.log").exists()  # refused before anything started
    code = ("import json, os; print(json.dumps({k: v for k, v in os.environ.items() "
            "if k.startswith('KOOPLINE_')}), flush=True)")
    with ServeProcess({"access_log": False, "api_tokens": ["a" * 16, "b" * 16], "http_port": 1234},
                      env={"OTHER": "1"}, inherit_env=False, log_path=tmp_path / "env.log",
                      command=[sys.executable, "-c", code]) as p:
        p.proc.wait(30)
    seen = json.loads(p.logs())
    assert seen["KOOPLINE_ACCESS_LOG"] == "false" and seen["KOOPLINE_HTTP_PORT"] == "1234"
    assert seen["KOOPLINE_API_TOKENS"] == "a" * 16 + "," + "b" * 16
    assert seen["KOOPLINE_GRPC_PORT"].isdigit()  # a free port was chosen
    assert p.url == "http://127.0.0.1:1234" and p.env["OTHER"] == "1"


def test_a_process_that_dies_is_reported_with_its_log(tmp_path):
    p = ServeProcess(log_path=tmp_path / "dead.log",
                     command=[sys.executable, "-c", "print('no bundle here'); raise SystemExit(3)"])
    with pytest.raises(RuntimeError, match=r"(?s)exited with status 3.*no bundle here"):
        p.wait_ready(timeout=60)
    assert p.stop() == 3 and p.stop() == 3  # idempotent


def test_stop_terminates_a_process_that_never_gets_ready(tmp_path):
    with ServeProcess(log_path=tmp_path / "slow.log",
                      command=[sys.executable, "-c", "import time; time.sleep(600)"]) as p:
        with pytest.raises(TimeoutError, match="not listening after 0.5 s"):
            p.wait_listening(timeout=0.5)
    assert p.proc.returncode is not None and p.proc.returncode < 0  # SIGTERM
