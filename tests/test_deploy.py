"""The Dockerfile lints clean; the Kubernetes manifests validate and agree with the service."""

import shutil
import subprocess
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
MANIFESTS = sorted((ROOT / "deploy" / "kubernetes").glob("*.yaml"))


def test_hadolint() -> None:
    done = subprocess.run(
        [shutil.which("hadolint") or "hadolint", str(ROOT / "Dockerfile")],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout + done.stderr


def test_manifests_validate_against_the_kubernetes_schema() -> None:
    command = [
        shutil.which("kubernetes-validate") or "kubernetes-validate",
        "--strict",
        *map(str, MANIFESTS),
    ]
    done = subprocess.run(command, capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.count("passed") + done.stderr.count("passed") == len(MANIFESTS) == 3


def _settings_of(env: dict[str, str], monkeypatch):
    """The server's settings from a manifest's environment: each MVS2D_* value must be one it
    takes (a value out of range stops the server)."""
    from service.settings import Settings

    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return Settings()


def test_the_deployment_matches_the_service_settings(monkeypatch) -> None:
    deployment = yaml.safe_load((ROOT / "deploy" / "kubernetes" / "deployment.yaml").read_text())
    pod = deployment["spec"]["template"]["spec"]
    container = pod["containers"][0]
    env = {e["name"]: e["value"] for e in container["env"]}
    assert _settings_of(env, monkeypatch).threads == int(env["MVS2D_THREADS"])
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert env["MVS2D_THREADS"] == container["resources"]["limits"]["cpu"]
    assert pod["terminationGracePeriodSeconds"] > float(env["MVS2D_DRAIN_SECONDS"])
    assert container["ports"][0]["containerPort"] == 8000


def test_the_kserve_predictor_is_a_valid_container_on_the_v2_routes(
    tmp_path: Path, monkeypatch
) -> None:
    """kubernetes-validate knows no KServe CRD: the predictor's pod part (containers, volumes)
    is validated as a Pod, and its probes and port are checked against the service."""
    from service.app import ROUTERS

    service = yaml.safe_load((ROOT / "deploy" / "kserve" / "inferenceservice.yaml").read_text())
    assert (service["apiVersion"], service["kind"]) == (
        "serving.kserve.io/v1beta1",
        "InferenceService",
    )
    predictor = service["spec"]["predictor"]
    pod = {
        "apiVersion": "v1",
        "kind": "Pod",
        "metadata": {"name": "mvs2d-predictor"},
        "spec": {"containers": predictor["containers"], "volumes": predictor["volumes"]},
    }
    (tmp_path / "pod.yaml").write_text(yaml.safe_dump(pod))
    command = [shutil.which("kubernetes-validate") or "kubernetes-validate", "--strict"]
    done = subprocess.run([*command, str(tmp_path / "pod.yaml")], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    container = predictor["containers"][0]
    env = {e["name"]: e["value"] for e in container["env"]}
    assert _settings_of(env, monkeypatch).port == 8080
    routes = {route.path for router in ROUTERS for route in router.routes}
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert container[probe]["httpGet"]["path"] in routes, probe
        assert container[probe]["httpGet"]["port"] == int(env["MVS2D_PORT"])
    assert container["ports"][0]["containerPort"] == int(env["MVS2D_PORT"]) == 8080
    assert env["MVS2D_THREADS"] == container["resources"]["limits"]["cpu"]
    assert predictor["containerConcurrency"] == int(env["MVS2D_QUEUE_SIZE"])
