"""`koopline model ...` end to end on the toy line, and the Table-1 report."""

from __future__ import annotations

import json

import pytest
from koopline.model_store.evaluate import evaluate, plot_predictions, write_report
from koopline.model_store.toy_line import press_bake_data, write_press_bake_dataset

from koopline.cli import main


@pytest.fixture
def datasets(tmp_path):
    write_press_bake_dataset(tmp_path / "train", n_batches=10)
    write_press_bake_dataset(tmp_path / "test", fmt="parquet", n_batches=2, seed=3)
    return tmp_path


def test_train_publish_list_show_verify_activate(datasets, capsys):
    d = datasets
    reg = ["--registry", str(d / "reg")]
    assert main(["model", "train", "--data", str(d / "train"), "--test", str(d / "test"),
                 "--out", str(d / "b"), "--set", "latent_dim=4", "--set", "hidden=8", "--epochs", "3",
                 "--version", "toy-sdk-1", "--publish", "--activate", *reg]) == 0
    assert main(["model", "train", "--kind", "linear", "--data", str(d / "train"), "--out", str(d / "l"),
                 "--version", "toy-lin-1", *reg]) == 0
    assert main(["model", "publish", str(d / "l"), *reg]) == 0
    capsys.readouterr()
    assert main(["model", "list", *reg]) == 0
    out = capsys.readouterr().out
    assert "* toy-sdk-1" in out and "  toy-lin-1  linear" in out
    assert main(["model", "show", *reg]) == 0
    out = capsys.readouterr().out
    assert "version:      toy-sdk-1" in out and "oven_temp=" in out and "test normalised RMSE" in out
    assert main(["model", "show", "toy-lin-1", "--json", *reg]) == 0
    assert json.loads(capsys.readouterr().out)["kind"] == "linear"
    assert main(["model", "verify", "toy-lin-1", *reg]) == 0
    assert main(["model", "activate", "toy-lin-1", *reg]) == 0
    (d / "reg" / "toy-sdk-1" / "weights.npz").write_bytes(b"x")
    capsys.readouterr()
    assert main(["model", "verify", "toy-sdk-1", *reg]) == 2
    assert "weights.npz is corrupt" in capsys.readouterr().err
    assert main(["model", "activate", "toy-sdk-1", *reg]) == 2
    assert (d / "reg" / "active").read_text().strip() == "toy-lin-1"


def test_cli_rejects_bad_arguments(datasets, capsys):
    d = datasets
    assert main(["model", "train", "--data", str(d / "train"), "--out", str(d / "b"), "--set", "bogus=1"]) == 2
    assert "invalid SDK settings" in capsys.readouterr().err
    assert main(["model", "train", "--data", str(d / "nope"), "--out", str(d / "b")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["model", "evaluate", "--train", str(d / "train"), "--test", str(d / "test"),
                 "--models", "sdk,gpt"]) == 2
    assert "unknown models ['gpt']" in capsys.readouterr().err
    assert not (d / "b").exists()


def test_evaluate_report_and_plot(tmp_path):
    train, test = press_bake_data(n_batches=10), press_bake_data(n_batches=2, seed=3)
    keep = {}
    r = evaluate(train, test, ["sdk", "ann", "linear", "hybrid"], range(2),
                 {"latent_dim": 4, "hidden": 8, "max_epochs": 3}, progress=False, keep=keep)
    assert r.skipped.keys() == {"hybrid"}
    s = r.summary()
    assert set(s["models"]) == {"sdk", "ann", "linear"}
    assert set(s["models"]["sdk"]) == {"press.thickness", "bake.hardness", "bake.final_thickness"}
    assert len(r.rmse["sdk"]["bake.hardness"]) == 2 and len(r.rmse["linear"]["bake.hardness"]) == 1
    assert "final_thickness-thickness" in s["deviation_error"]["ann"]
    jpath, mpath = write_report(r, tmp_path)
    doc = json.loads(jpath.read_text())
    assert doc["models"]["ann"]["press.thickness"]["rmse_std"] >= 0 and doc["machine"]["cores"] >= 1
    assert "| sdk |" in mpath.read_text()
    png = plot_predictions(test, keep, tmp_path / "fig.png")
    assert png.stat().st_size > 10_000


def test_train_reference_publishes_activates_and_reports(datasets, capsys):
    d = datasets
    args = ["model", "train-reference", "--train", str(d / "train"), "--test", str(d / "test"),
            "--registry", str(d / "reg"), "--results", str(d / "res"),
            "--set", "latent_dim=4", "--set", "hidden=8", "--epochs", "3"]
    assert main(args) == 0
    from koopline.model_store.registry import Registry

    reg = Registry(d / "reg")
    kinds = {s.kind: s.version for s in reg.list()}
    assert set(kinds) == {"sdk", "linear"} and reg.active_version() == kinds["sdk"]
    assert kinds["sdk"].startswith("press-bake-sdk-")
    doc = json.loads((d / "res" / "training.json").read_text())
    assert doc["epochs"] == 3 and doc["train_s"] > 0 and doc["peak_rss_mb"] > 0 and "machine" in doc
    md = (d / "res" / "training.md").read_text()
    assert "| sdk | final_thickness-thickness | oven_temp |" in md
    # the same data and settings give the same bundles: publishing again is a no-op
    assert main(args) == 0
    assert len(reg.versions()) == 2
