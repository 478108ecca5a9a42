"""A line that is not R2R, taken from recorded data to a shadow report with CLI commands
only: `line init` → edit → `line check` → `model train` → `model score` → `koopline serve`
→ `koopline shadow`; the report opened in Debian's headless chromium.

The line is tests/own_line/foil_line.py: 4 stages, its own names and units, qualities in
metres, a slow heater.  Training data as CSV, the held-out run as Parquet.
"""

from __future__ import annotations

import base64
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from foil_line import CONTROLLABLE, QUALITY_PATTERN, UNITS, edit_schema, foil_table, write_table
from servicekit import API_TOKEN, ServeProcess

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


def koopline(*args: str, cwd: Path, ok: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "koopline", *args], cwd=cwd, capture_output=True,
                       text=True, timeout=timeout)
    if ok:
        assert r.returncode == 0, f"koopline {' '.join(args)} -> {r.returncode}\n{r.stdout}\n{r.stderr}"
    return r


@pytest.fixture(scope="module")
def line(tmp_path_factory):
    """The whole journey, each step one CLI command; the outputs for the tests below."""
    work = tmp_path_factory.mktemp("own-line")
    train_csv = write_table(foil_table(n_trials=3, per_trial=200, seed=1), work / "recorded" / "foil.csv")
    test_pq = write_table(foil_table(n_trials=1, per_trial=40, seed=2), work / "held-out" / "foil.parquet")
    out: dict = {"work": work}

    out["init"] = koopline("line", "init", "--data", str(train_csv), "--quality-pattern",
                           QUALITY_PATTERN, "--margin", "0.3", cwd=work)
    schema_path = train_csv.parent / "schema.json"
    out["drafted"] = json.loads(schema_path.read_text())
    out["check_draft"] = koopline("line", "check", str(schema_path), cwd=work, ok=False)

    # the engineer's edit, on the JSON as a person would make it
    schema_path.write_text(json.dumps(edit_schema(json.loads(schema_path.read_text())), indent=2))
    out["schema"] = json.loads(schema_path.read_text())
    out["check"] = koopline("line", "check", str(schema_path), "--data", str(train_csv), cwd=work)
    out["check_test"] = koopline("line", "check", str(schema_path), "--data", str(test_pq), cwd=work)

    bundle = work / "bundle"
    koopline("model", "train", "--data", str(train_csv), "--out", str(bundle), "--epochs", "25",
             "--set", "hidden=32", "--set", "latent_dim=8", "--set", "batch_size=64", cwd=work)
    koopline("model", "publish", str(bundle), "--registry", str(work / "registry"), "--activate", cwd=work)
    out["show"] = koopline("model", "show", "--registry", str(work / "registry"), cwd=work)
    out["score_text"] = koopline("model", "score", str(bundle), "--data", str(test_pq), "--json",
                                 str(work / "score.json"), cwd=work).stdout
    out["score"] = json.loads((work / "score.json").read_text())

    svc = ServeProcess(work / "registry", work / "solver-cache", work / "logs",
                       KOOPLINE_ADVISORY_LINES="shadow", KOOPLINE_LATENCY_BUDGET_MS="50")
    try:
        svc.wait_ready(timeout=240)
        token = work / "token"
        token.write_text(API_TOKEN + "\n")
        out["shadow_stdout"] = koopline("shadow", "--service", svc.url, "--data", str(test_pq),
                                        "--out", str(work / "shadow"), "--token-file", str(token),
                                        cwd=work).stdout
    finally:
        svc.stop()
    out["report"] = json.loads((work / "shadow" / "shadow.json").read_text())
    out["html"] = work / "shadow" / "shadow.html"
    return out


def test_line_init_drafts_stages_and_leaves_the_engineering_to_the_user(line):
    d = line["drafted"]
    assert [st["name"] for st in d["stages"]] == ["cast", "heat", "stretch", "wind"]
    assert [q["name"] for q in d["stages"][3]["qualities"]] == ["wind_thickness", "wind_width"]
    assert d["id_column"] == "product_id" and d["group_column"] == "trial"
    every = [v for st in d["stages"] for v in [*st["inputs"], *st["qualities"]]]
    assert all(v["unit"] == "" for v in every)
    assert not any(v.get("controllable") for st in d["stages"] for v in st["inputs"])
    assert all(q["weight"] == 0 and "target" not in q for st in d["stages"] for q in st["qualities"])
    # physical ranges from the data, widened by the margin
    data = foil_table(n_trials=3, per_trial=200, seed=1)
    for v in every:
        lo, hi = v["physical_range"]
        span = np.ptp(data[v["name"]])
        assert lo < data[v["name"]].min() - 0.2 * span and hi > data[v["name"]].max() + 0.2 * span
    # the draft is not usable yet, and check says exactly why
    c = line["check_draft"]
    assert c.returncode == 1
    assert "stages[1].inputs[0] (heat_power).unit: empty" in c.stdout
    assert "no input of stages 2..N is controllable" in c.stdout
    assert "no quality is an objective" in c.stdout


def test_line_check_passes_the_edited_schema_on_csv_and_parquet(line):
    assert "OK, line 'foil': 4 stages, 8 inputs (3 controllable), 5 qualities" in line["check"].stdout
    assert "foil.parquet OK" in line["check_test"].stdout


def test_model_show_prints_the_recipe_and_units(line):
    out = line["show"].stdout
    assert "recipe:       preset 'default'" in out
    assert "heat_power=" in out and " kW*" in out  # nominal set points with their units
    assert "gain" in out and "/kW" in out  # deviation gains carry units


def test_score_beats_predicting_the_mean_on_every_quality(line):
    s = line["score"]
    assert s["n_products"] == 40 and set(s["trials"]) == {"0"}
    q = s["overall"]["qualities"]
    assert set(q) == {"cast.cast_thickness", "heat.heat_width", "stretch.stretch_thickness",
                      "wind.wind_thickness", "wind.wind_width"}
    for key, e in q.items():
        assert e["unit"] == UNITS[key.split(".")[1]]
        assert e["rmse"] < 0.7 * e["rmse_predict_mean"], (key, e)
        assert e["rmse_normalised"] == pytest.approx(e["rmse"] / (e["rmse_predict_mean"] /
                                                     e["rmse_predict_mean_normalised"]))
    assert set(s["overall"]["deviations"]) == {"wind_width-heat_width"}
    # metres are printed SI-prefixed, not as 0.00 m
    assert re.search(r"stretch\.stretch_thickness\s+\d+(\.\d+)? nm", line["score_text"])
    assert " 0.00 m" not in line["score_text"]


def test_shadow_replays_every_product_and_stays_inside_the_envelope(line):
    r = line["report"]
    s = r["summary"]
    assert r["n_products"] == 40 and s["rejected"] == 0 and s["products_complete"] == 40
    assert s["posts"] == 40 * 4 and len(r["posts"]) == 160
    assert s["advisory"] == 160  # the service runs line 'shadow' in advisory mode
    stage_of = {v["name"]: k for k, st in enumerate(line["schema"]["stages"], start=1)
                for v in st["inputs"] if v.get("controllable")}
    n_commands = 0
    for p in r["posts"]:
        assert sorted(int(j) for j in p["commands"]) == list(range(p["stage"] + 1, 5)) or p["fallback"]
        for j, cmds in p["commands"].items():
            for name, c in cmds.items():
                bounds, max_delta = CONTROLLABLE[name]
                assert stage_of[name] == int(j)
                assert bounds[0] - 1e-9 <= c["setpoint"] <= bounds[1] + 1e-9, (p["product"], name, c)
                assert abs(c["delta"]) <= max_delta * (1 + 1e-9), (p["product"], name, c)
                n_commands += 1
    assert n_commands >= 40 * 3 and s["outside_envelope"] == []
    # the controller predicts it removes part of the deviation it acts on
    ratios = [e["rms_deviation_with"] / e["rms_deviation_without"]
              for e in s["qualities"].values() if "rms_deviation_with" in e]
    assert len(ratios) == 3 and np.mean(ratios) < 1.0, ratios
    assert "commands outside the envelope" in line["shadow_stdout"]


def _png_ok(data: bytes) -> tuple[int, int]:
    """(width, height) of a PNG with some variation in it (not blank)."""
    import io

    from matplotlib import image

    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    px = image.imread(io.BytesIO(data), format="png")[..., :3]
    assert float(px.std()) > 0.05, "blank image"
    return px.shape[1], px.shape[0]


@pytest.fixture(scope="module")
def chromium():
    r = subprocess.run(["bash", str(ROOT / "tests" / "ensure_chromium.sh")], capture_output=True,
                       text=True, timeout=900)
    if r.returncode == 3:
        pytest.skip(r.stderr.strip())
    assert r.returncode == 0, r.stderr
    return r.stdout.strip().splitlines()[-1]


def _headless(chromium: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu",
                           "--hide-scrollbars", *args], capture_output=True, timeout=120)


def test_shadow_report_renders_in_headless_chromium(line, chromium):
    html = line["html"]
    text = html.read_text()
    assert "http://" not in text.split("<body>", 1)[1].replace(line["report"]["service"], ""), \
        "the report must not load anything"
    dom = _headless(chromium, "--dump-dom", html.as_uri())
    assert dom.returncode == 0, dom.stderr.decode()[-2000:]
    imgs = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([^"]+)"', dom.stdout.decode())
    assert [t for t, _ in imgs] == ["Measured vs predicted qualities", "Recommended vs actual set points",
                                    "Predicted improvement", "Solver, fallbacks and deadlines"]
    for _, b64 in imgs:
        w, h = _png_ok(base64.b64decode(b64))
        assert w >= 600 and h >= 150
    shot = line["work"] / "shadow_report.png"
    r = _headless(chromium, "--window-size=1100,2400", f"--screenshot={shot}", html.as_uri())
    assert r.returncode == 0 and shot.is_file(), r.stderr.decode()[-2000:]
    assert _png_ok(shot.read_bytes()) == (1100, 2400)
