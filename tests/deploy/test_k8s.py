"""The Kubernetes manifests render (`kubectl kustomize deploy/k8s`) and every rendered object
validates against the Kubernetes schema; the service's Deployment is hardened and pinned."""

from __future__ import annotations

import copy
import shutil
import subprocess
import tomllib
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
K8S = ROOT / "deploy" / "k8s"
#: the oldest Kubernetes release still supported upstream when written, and the newest schema
VERSIONS = ("1.32.0", kubernetes_validate.latest_version())


def _render_without_kubectl() -> list[dict]:
    """The kustomization's resources read by hand (no kubectl): files in order, with its
    `images` overrides applied to the containers."""
    kz = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    docs = [d for f in kz["resources"] for d in yaml.safe_load_all((K8S / f).read_text()) if d]
    overrides = {i["name"]: i for i in kz.get("images", [])}
    for d in docs:
        pod = d.get("spec", {}).get("template", {}).get("spec", {})
        for c in pod.get("initContainers", []) + pod.get("containers", []):
            name = c["image"].rsplit(":", 1)[0]
            if name in overrides:
                o = overrides[name]
                c["image"] = f"{o.get('newName', name)}:{o['newTag']}"
    return docs


def rendered() -> list[dict]:
    kubectl = shutil.which("kubectl")
    if kubectl is None:
        return _render_without_kubectl()
    out = subprocess.run([kubectl, "kustomize", str(K8S)], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, f"kubectl kustomize failed: {out.stderr}"
    return [d for d in yaml.safe_load_all(out.stdout) if d]


@pytest.fixture(scope="module")
def objects() -> list[dict]:
    docs = rendered()
    assert docs, "the kustomization renders nothing"
    return docs


def _one(objects, kind, name=None):
    found = [o for o in objects if o["kind"] == kind and (name is None or o["metadata"]["name"] == name)]
    assert len(found) == 1, f"expected one {kind} {name or ''}, got {len(found)}"
    return found[0]


def test_every_rendered_object_validates_against_the_kubernetes_schema(objects):
    for version in VERSIONS:
        for o in objects:
            kubernetes_validate.validate(o, version, strict=True)


def test_the_validator_rejects_a_misspelt_field(objects):
    bad = copy.deepcopy(_one(objects, "Deployment", "koopline"))
    bad["spec"]["template"]["spec"]["securityContext"]["runAsNonroot"] = True
    with pytest.raises(kubernetes_validate.ValidationError, match="runAsNonroot"):
        kubernetes_validate.validate(bad, VERSIONS[0], strict=True)


def test_the_fallback_reader_renders_what_kubectl_renders(objects):
    if shutil.which("kubectl") is None:
        pytest.skip("kubectl not installed: the fallback is the only renderer here")
    key = lambda o: (o["kind"], o["metadata"]["name"])  # noqa: E731
    assert sorted(map(key, _render_without_kubectl())) == sorted(map(key, objects))
    by = {key(o): o for o in _render_without_kubectl()}
    for o in objects:
        if o["kind"] in ("Deployment", "StatefulSet"):
            assert by[key(o)]["spec"]["template"]["spec"]["containers"][0]["image"] == \
                o["spec"]["template"]["spec"]["containers"][0]["image"]


def test_the_service_deployment_is_hardened_probed_and_pinned(objects):
    dep = _one(objects, "Deployment", "koopline")
    pod = dep["spec"]["template"]["spec"]
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert pod["securityContext"]["runAsUser"] != 0
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    for c in pod["initContainers"] + pod["containers"]:
        sc = c["securityContext"]
        assert sc["readOnlyRootFilesystem"] is True and sc["allowPrivilegeEscalation"] is False
        assert sc["capabilities"]["drop"] == ["ALL"]
        assert c["image"].endswith(f":{version}"), f"image not pinned to {version}: {c['image']}"
        assert c["resources"]["limits"]["memory"]
    (c,) = pod["containers"]
    assert {p: c[p]["httpGet"]["path"] for p in ("startupProbe", "livenessProbe", "readinessProbe")} \
        == {"startupProbe": "/healthz", "livenessProbe": "/healthz", "readinessProbe": "/readyz"}
    assert c["resources"]["requests"]["cpu"] and c["resources"]["limits"]["memory"]
    # with a read-only root, every writable mount is a volume: /tmp and the solver cache
    volumes = {v["name"]: v for v in pod["volumes"]}
    writable = {m["mountPath"] for m in c["volumeMounts"] if not m.get("readOnly")}
    assert writable == {"/tmp", "/var/cache/koopline"}
    assert all("emptyDir" in volumes[m["name"]] for m in c["volumeMounts"] if not m.get("readOnly"))
    # the PDB, the HPA and the NetworkPolicy act on these pods
    pdb = _one(objects, "PodDisruptionBudget")
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert pdb["spec"]["minAvailable"] < dep["spec"]["replicas"]
    hpa = _one(objects, "HorizontalPodAutoscaler")
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment",
                                             "name": "koopline"}
    assert hpa["spec"]["minReplicas"] >= 2 > pdb["spec"]["minAvailable"]
    np = _one(objects, "NetworkPolicy", "koopline")
    assert np["spec"]["podSelector"]["matchLabels"].items() <= labels.items()
    ports = {p["containerPort"] for p in c["ports"]}
    assert {p["port"] for r in np["spec"]["ingress"] for p in r["ports"]} == ports


def test_redis_is_a_statefulset_behind_a_service_the_config_points_at(objects):
    sts = _one(objects, "StatefulSet", "koopline-redis")
    svc = _one(objects, "Service", sts["spec"]["serviceName"])
    assert svc["spec"]["selector"].items() <= sts["spec"]["template"]["metadata"]["labels"].items()
    cfg = _one(objects, "ConfigMap", "koopline-config")["data"]
    assert cfg["KOOPLINE_STATE_BACKEND"] == "redis"
    assert cfg["KOOPLINE_REDIS_URL"].startswith(f"redis://{svc['metadata']['name']}:6379/")
    image = sts["spec"]["template"]["spec"]["containers"][0]["image"]
    assert ":" in image and not image.endswith(":latest")
