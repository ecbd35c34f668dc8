"""deploy/k8s validated offline with kubernetes-validate (strict: unknown fields are errors) against named
Kubernetes releases, and checked for what the deployment promises: probes, limits, non-root, read-only root."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

from tests.deploy.dockerfile import ROOT, stages

K8S = ROOT / "deploy" / "k8s"
# The oldest release still commonly run and the newest the validator knows.
KUBERNETES_VERSIONS = ("1.33.0", "1.37.0")


def _documents() -> list[tuple[Path, dict[str, Any]]]:
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    documents = []
    for name in kustomization["resources"]:
        for document in yaml.safe_load_all((K8S / name).read_text()):
            if document:
                documents.append((K8S / name, document))
    return documents


def _one(kind: str, name: str) -> dict[str, Any]:
    (found,) = [d for _, d in _documents() if d["kind"] == kind and d["metadata"]["name"] == name]
    return found


def test_kustomization_lists_every_manifest() -> None:
    listed = set(yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"])
    assert listed == {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}


@pytest.mark.parametrize("version", KUBERNETES_VERSIONS)
def test_manifests_validate_strictly(version: str) -> None:
    kinds = set()
    for path, document in _documents():
        try:
            kubernetes_validate.validate(document, version, strict=True)
        except kubernetes_validate.ValidationError as exc:
            raise AssertionError(
                f"{path.name}: {document['kind']} fails Kubernetes {version}: {exc}"
            ) from None
        kinds.add(document["kind"])
    assert {"Deployment", "Service", "HorizontalPodAutoscaler", "ConfigMap"} <= kinds


def test_validation_catches_a_misspelt_field() -> None:
    deployment = copy.deepcopy(_one("Deployment", "irvs-service"))
    container = deployment["spec"]["template"]["spec"]["containers"][0]
    container["readinesProbe"] = container.pop("readinessProbe")
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(deployment, KUBERNETES_VERSIONS[0], strict=True)


def test_service_deployment_probes_limits_and_security() -> None:
    pod = _one("Deployment", "irvs-service")["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert (
        set(container["resources"]["requests"]) == set(container["resources"]["limits"]) == {"cpu", "memory"}
    )
    security = container["securityContext"]
    assert security["readOnlyRootFilesystem"] is True and security["allowPrivilegeEscalation"] is False
    assert security["capabilities"]["drop"] == ["ALL"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    # The user is the image's non-root one, so the mounted files and the image agree.
    (user,) = stages()[-1].all("USER")
    assert str(pod["securityContext"]["runAsUser"]) == user.args.split(":")[0]
    # The model comes read-only from a volume, at the path --model names.
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    model_path = Path(container["args"][container["args"].index("--model") + 1])
    assert mounts[str(model_path.parent)]["readOnly"] is True
    volume = {v["name"]: v for v in pod["volumes"]}[mounts[str(model_path.parent)]["name"]]
    assert (
        volume["persistentVolumeClaim"]["claimName"]
        == _one("PersistentVolumeClaim", "irvs-models")["metadata"]["name"]
    )
    # The service is asked to drain before the kubelet's grace period runs out.
    env = {e["name"]: e.get("value") for e in container["env"]}
    assert pod["terminationGracePeriodSeconds"] > float(env["IRVS_DRAIN_TIMEOUT_S"])
    assert env["IRVS_ZENOH_CONNECT"] == "tcp/irvs-zenoh-router:7447"


def test_services_and_autoscaler_point_at_their_deployments() -> None:
    for name in ("irvs-service", "irvs-zenoh-router"):
        deployment = _one("Deployment", name)
        service = _one("Service", name)
        assert service["spec"]["selector"] == deployment["spec"]["selector"]["matchLabels"]
        ports = {p["name"] for c in deployment["spec"]["template"]["spec"]["containers"] for p in c["ports"]}
        assert {p["targetPort"] for p in service["spec"]["ports"]} <= ports
    hpa = _one("HorizontalPodAutoscaler", "irvs-service")
    assert hpa["spec"]["scaleTargetRef"] == {
        "apiVersion": "apps/v1",
        "kind": "Deployment",
        "name": "irvs-service",
    }
    assert 1 <= hpa["spec"]["minReplicas"] < hpa["spec"]["maxReplicas"]


def test_router_config_map_is_the_repository_router_config() -> None:
    config_map = _one("ConfigMap", "irvs-zenoh-config")
    assert config_map["data"]["router.json5"] == (ROOT / "deploy" / "zenoh" / "router.json5").read_text()
    pod = _one("Deployment", "irvs-zenoh-router")["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    mount = {m["name"]: m for m in container["volumeMounts"]}["config"]
    assert {v["name"]: v for v in pod["volumes"]}["config"]["configMap"]["name"] == "irvs-zenoh-config"
    assert container["args"] == ["-c", f"{mount['mountPath']}/router.json5"]
    assert container["image"].startswith("eclipse/zenoh:")
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
