"""The machine every benchmark file records: its Python speed beside the rest."""

from __future__ import annotations

import pytest
from koopline.model_store.provenance import host_text, machine_info, python_speed


def test_the_speed_probe_times_the_loop_and_reports_its_spread():
    s = python_speed(samples=3, iterations=100_000)
    assert s["samples"] == 3
    assert 0 < s["fastest_ms"] <= s["loop_ms"] <= s["slowest_ms"]
    # scaled to a million additions: a tenth of the loop takes a tenth of the time, so the
    # figure is the same order whatever the sample's length (hosts drift by 2x, not 10x)
    full = python_speed(samples=1)["loop_ms"]
    assert full / 5 < s["loop_ms"] < full * 5


@pytest.mark.parametrize("samples, iterations", [(0, 10), (3, 0), (-1, 10)])
def test_the_speed_probe_refuses_an_empty_sample(samples, iterations):
    with pytest.raises(ValueError, match="samples and iterations must be >= 1"):
        python_speed(samples, iterations)


def test_machine_info_records_the_speed_now_and_where_given_before_the_run():
    m = machine_info()
    assert m["speed"]["loop_ms"] > 0 and "speed_before" not in m
    assert "a Python loop of a million additions" in host_text(m)
    before = {"loop_ms": 143.0, "fastest_ms": 140.0, "slowest_ms": 150.0, "samples": 3}
    m = machine_info(before)
    assert m["speed_before"] == before
    text = host_text(m)
    assert text.startswith(f"{m['cores']} cores (")
    assert f"143 ms before the run, {m['speed']['loop_ms']:g} ms after" in text


def test_host_text_of_an_older_file_without_the_speed():
    m = {"cores": 2, "cpu_model": "AMD EPYC",
         "idle": {"text": "idle vCPUs do not halt at once (cpuidle driver none)"}}
    assert host_text(m) == "2 cores (AMD EPYC; idle vCPUs do not halt at once (cpuidle driver none))"
