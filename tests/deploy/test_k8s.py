"""deploy/k8s validated offline with kubernetes-validate (strict: unknown fields are errors) against named
Kubernetes releases, and checked for what the deployment promises: probes, limits, non-root, read-only root. The
GPU variant (deploy/k8s-gpu, a kustomize overlay of JSON patches) is applied here and held to the same checks."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

from tests.deploy.dockerfile import ROOT, stages

K8S = ROOT / "deploy" / "k8s"
K8S_GPU = ROOT / "deploy" / "k8s-gpu"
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


def _gpu_documents() -> list[tuple[Path, dict[str, Any]]]:
    """The base documents with the GPU overlay's patches applied (what `kubectl apply -k deploy/k8s-gpu` sends)."""
    overlay = yaml.safe_load((K8S_GPU / "kustomization.yaml").read_text())
    assert overlay["resources"] == ["../k8s"] and set(overlay) == {
        "apiVersion",
        "kind",
        "resources",
        "patches",
    }
    documents = copy.deepcopy(_documents())
    for patch in overlay["patches"]:
        target = patch["target"]
        (document,) = [
            d for _, d in documents if d["kind"] == target["kind"] and d["metadata"]["name"] == target["name"]
        ]
        for op in yaml.safe_load(patch["patch"]):
            _json_patch(document, op)
    return documents


def _json_patch(document: dict[str, Any], op: dict[str, Any]) -> None:
    """One RFC 6902 add or replace (the ops the overlay uses); a path that does not resolve fails."""
    *parents, last = [p.replace("~1", "/").replace("~0", "~") for p in op["path"].split("/")[1:]]
    node: Any = document
    for part in parents:
        node = node[int(part)] if isinstance(node, list) else node[part]
    if op["op"] == "add" and isinstance(node, list):
        node.insert(len(node) if last == "-" else int(last), op["value"])
    elif op["op"] == "add":
        node[last] = op["value"]
    elif op["op"] == "replace":
        key = int(last) if isinstance(node, list) else last
        assert isinstance(node, list) or key in node, f"replace of {op['path']}, which the base lacks"
        node[key] = op["value"]
    else:
        raise AssertionError(f"the overlay uses op {op['op']!r}, which this test does not apply")


def _one(kind: str, name: str, documents: list[tuple[Path, dict[str, Any]]] | None = None) -> dict[str, Any]:
    (found,) = [
        d for _, d in (documents or _documents()) if d["kind"] == kind and d["metadata"]["name"] == name
    ]
    return found


def test_kustomization_lists_every_manifest() -> None:
    listed = set(yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"])
    assert listed == {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}


@pytest.mark.parametrize("variant", ["cpu", "gpu"])
@pytest.mark.parametrize("version", KUBERNETES_VERSIONS)
def test_manifests_validate_strictly(version: str, variant: str) -> None:
    kinds = set()
    for path, document in _documents() if variant == "cpu" else _gpu_documents():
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


@pytest.mark.parametrize("variant", ["cpu", "gpu"])
def test_service_deployment_probes_limits_and_security(variant: str) -> None:
    documents = _documents() if variant == "cpu" else _gpu_documents()
    pod = _one("Deployment", "irvs-service", documents)["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    # Every probe asks the probes' own listener: the image's IRVS_HEALTH_PORT, which no traffic can starve.
    ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    health_port = next(
        value for env in stages()[-1].all("ENV") for value in _env_values(env.args, "IRVS_HEALTH_PORT")
    )
    assert ports["probes"] == int(health_port) != ports["http"]
    for kind in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert container[kind]["httpGet"]["port"] == "probes", kind
    resources = {"cpu", "memory"} | ({"nvidia.com/gpu"} if variant == "gpu" else set())
    assert set(container["resources"]["requests"]) == set(container["resources"]["limits"]) == resources
    security = container["securityContext"]
    assert security["readOnlyRootFilesystem"] is True and security["allowPrivilegeEscalation"] is False
    assert security["capabilities"]["drop"] == ["ALL"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    # The user is the image's non-root one, so the mounted files and the image agree.
    (user,) = stages()[-1].all("USER")
    assert str(pod["securityContext"]["runAsUser"]) == user.args.split(":")[0]
    # The models come read-only from a volume, the repository --model-repository names (followed: poll).
    mounts = {m["mountPath"]: m for m in container["volumeMounts"]}
    args = container["args"]
    repository = args[args.index("--model-repository") + 1]
    assert args[args.index("--model-control-mode") + 1] == "poll"
    assert mounts[repository]["readOnly"] is True
    volume = {v["name"]: v for v in pod["volumes"]}[mounts[repository]["name"]]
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


def test_gpu_variant_asks_for_one_gpu_and_serves_cuda_from_the_gpu_image() -> None:
    from service.settings import ServiceSettings

    base = _one("Deployment", "irvs-service")["spec"]["template"]["spec"]
    gpu = _one("Deployment", "irvs-service", _gpu_documents())["spec"]["template"]["spec"]
    (container,) = gpu["containers"]
    assert container["resources"]["limits"]["nvidia.com/gpu"] == "1"
    assert container["resources"]["requests"]["nvidia.com/gpu"] == "1"
    env = {e["name"]: e.get("value") for e in container["env"]}
    assert env["IRVS_DEVICE"] == "cuda"
    assert ServiceSettings(model="/models/kitchen.onnx", device=env["IRVS_DEVICE"]).device == "cuda"
    # The image the GPU build argument makes (--build-arg IRVS_DEVICE=gpu, read by the build stage), at the
    # base's version.
    assert container["image"] == base["containers"][0]["image"] + "-gpu"
    assert any(a.args == "IRVS_DEVICE=cpu" for a in stages()[0].all("ARG"))
    assert {"key": "nvidia.com/gpu", "operator": "Exists", "effect": "NoSchedule"} in gpu["tolerations"]
    # Nothing else moved: the base's pod with the patched fields put back is the GPU pod.
    restored = copy.deepcopy(gpu)
    (patched,) = restored["containers"]
    patched["image"] = base["containers"][0]["image"]
    patched["env"] = [e for e in patched["env"] if e["name"] != "IRVS_DEVICE"]
    patched["resources"] = base["containers"][0]["resources"]
    patched["startupProbe"] = base["containers"][0]["startupProbe"]
    del restored["tolerations"]
    assert restored == base


def test_the_overlay_patcher_refuses_a_path_the_base_lacks() -> None:
    document = copy.deepcopy(_one("Deployment", "irvs-service"))
    with pytest.raises(AssertionError, match="which the base lacks"):
        _json_patch(document, {"op": "replace", "path": "/spec/template/spec/nodeName", "value": "x"})


def _env_values(args: str, name: str) -> list[str]:
    """The value(s) an ENV instruction gives `name` (`ENV A=1 \\ B=2` form)."""
    return [part.split("=", 1)[1] for part in args.replace("\\", " ").split() if part.startswith(f"{name}=")]
