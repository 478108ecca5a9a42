"""The deployment files agree with the code: every setting they set exists, every metric the
dashboard queries is exported."""

from __future__ import annotations

import json
import re
from pathlib import Path

import yaml
from koopline.service.metrics import ServiceMetrics
from koopline.service.settings import ServiceSettings
from prometheus_client import CollectorRegistry

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
#: dashboard panels ahead of their metric (deploy/README.md says which show no data yet)
PENDING_METRICS = {"koopline_drift_state"}


def _env_names() -> set[str]:
    names = set(re.findall(r"\b(KOOPLINE_[A-Z_]+)\b", (DEPLOY / "Dockerfile").read_text()))
    for f in [DEPLOY / "compose.yaml", *sorted((DEPLOY / "k8s").glob("*.yaml"))]:
        for doc in yaml.safe_load_all(f.read_text()):
            names |= set(re.findall(r"\b(KOOPLINE_[A-Z_]+)\b", json.dumps(doc)))
    return names


def test_every_env_var_in_deploy_is_a_setting():
    fields = {f"KOOPLINE_{name.upper()}" for name in ServiceSettings.model_fields}
    unknown = sorted(_env_names() - fields)
    assert not unknown, f"deploy files set unknown settings: {unknown}"


def test_every_dashboard_metric_is_exported():
    reg = CollectorRegistry()
    ServiceMetrics(reg)
    exported = set()
    for fam in reg.collect():
        exported |= {s.name for s in fam.samples} | {fam.name}
    dash = json.loads((DEPLOY / "grafana" / "koopline-dashboard.json").read_text())
    exprs = [t["expr"] for p in dash["panels"] for t in p["targets"]]
    used = {m for e in exprs for m in re.findall(r"\b((?:koopline|process)_[a-z_]+)\b", e)}
    # histogram/counter samples only appear once observed; accept their declared suffixes
    missing = sorted(m for m in used if m not in exported and m not in PENDING_METRICS
                     and not any(m == f"{x}{s}" for x in exported for s in ("_bucket", "_total")))
    assert used and not missing, f"dashboard queries metrics nobody exports: {missing}"
    readme = (DEPLOY / "README.md").read_text()
    for m in PENDING_METRICS & used:
        assert m in readme, f"deploy/README.md does not say that {m}'s panel has no data yet"
