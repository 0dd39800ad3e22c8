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


def test_the_deployment_matches_the_service_settings() -> None:
    deployment = yaml.safe_load((ROOT / "deploy" / "kubernetes" / "deployment.yaml").read_text())
    pod = deployment["spec"]["template"]["spec"]
    container = pod["containers"][0]
    env = {e["name"]: e["value"] for e in container["env"]}
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert env["MVS2D_THREADS"] == container["resources"]["limits"]["cpu"]
    assert pod["terminationGracePeriodSeconds"] > float(env["MVS2D_DRAIN_SECONDS"])
    assert container["ports"][0]["containerPort"] == 8000
