"""`koopline sim ...`: real runs of the commands, and clear refusals of bad arguments."""

from __future__ import annotations

import json

import pytest
from koopline.model_store.schema import StageSchema
from koopline.simulator.dataset import load_dataset
from koopline.simulator.r2r_schema import r2r_schema

import koopline.cli as koopline_cli


def _run(argv):
    return koopline_cli.main(argv)


@pytest.mark.parametrize(
    "argv,message",
    [
        (["sim", "generate", "--trials", "0"], "--trials: must be a positive integer, got 0"),
        (["sim", "generate", "--trials", "many"], "expected a positive integer, got 'many'"),
        (["sim", "generate", "--duration", "5"], "--duration: must be between 10 and 3600 s"),
        (["sim", "generate", "--seed", "-1"], "--seed: must be a non-negative integer, got -1"),
        (["sim", "generate", "--workers", "0"], "--workers: must be a positive integer"),
        (["sim", "scenarios", "--seed", "x"], "--seed: expected a non-negative integer"),
        (["sim", "plot", "d", "--trial", "1"], "the following arguments are required: --out"),
        (["sim", "frobnicate"], "invalid choice: 'frobnicate'"),
    ],
)
def test_cli_rejects_bad_arguments(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        _run(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_errors_name_the_problem(tmp_path, capsys):
    assert _run(["sim", "plot", str(tmp_path / "none"), "--out", str(tmp_path / "x.png")]) == 2
    assert "dataset folder" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("x")
    assert _run(["sim", "generate", "--out", str(f), "--trials", "1", "--duration", "10"]) == 2
    assert "exists and is not a folder" in capsys.readouterr().err
    assert _run(["sim", "schema", "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_schema_command_writes_the_r2r_schema(tmp_path):
    out = tmp_path / "s" / "schema.json"
    assert _run(["sim", "schema", "--out", str(out)]) == 0
    s = StageSchema.load(out)
    assert s == r2r_schema()
    assert [st.name for st in s.stages] == ["I", "II", "III"]
    assert s.stage(1).input_names == ["v0", "u0", "v1", "dv1", "u1", "Gamma1", "t1_sp"]
    ctrl = {v.name: v for st in s.stages for v in st.controllable}
    assert ctrl["t2_sp"].bounds == (10.0, 90.0) and ctrl["Gamma3"].bounds == (25.0, 70.0)
    tracks = {q.name: q.target.quality for st in s.stages for q in st.qualities
              if q.target.kind == "track"}
    assert tracks == {"l2": "l1", "l3": "l1"}


def test_generate_then_plot(tmp_path, capsys):
    ds = tmp_path / "train"
    assert _run(["sim", "generate", "--out", str(ds), "--trials", "2", "--duration", "40",
                 "--seed", "2", "--workers", "1"]) == 0
    d = load_dataset(ds)
    assert sorted(set(d.column("trial").tolist())) == [0, 1]
    assert json.loads((ds / "manifest.json").read_text())["kind"] == "training"
    png = tmp_path / "trial1.png"
    assert _run(["sim", "plot", str(ds), "--trial", "1", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    assert _run(["sim", "plot", str(ds), "--trial", "9", "--out", str(png)]) == 2
    assert "trial 9 not found" in capsys.readouterr().err
