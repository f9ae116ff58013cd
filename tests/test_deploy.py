"""The deployment files (Dockerfile, deploy/) agree with the server they deploy.

Why: the image, compose file and Kubernetes manifests configure the server by NERFGRAD_*
variables, probe it on paths and reach it on ports. None of that is exercised by the Python
suite (building and running an image needs Docker: `make docker-smoke`), so a renamed flag or
route would silently break a deployment. These checks are static and need neither Docker nor
the network.
"""

from __future__ import annotations

import re
from pathlib import Path

from nerfgrad.api.rest import create_app
from nerfgrad.dataplane import GeometryService
from nerfgrad.server import ServeConfig
from nerfgrad.settings import Table

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "Dockerfile"
COMPOSE = ROOT / "deploy" / "docker-compose.yml"
K8S = ROOT / "deploy" / "k8s"
DEPLOY_FILES = [DOCKERFILE, COMPOSE, *sorted(K8S.glob("*.yaml"))]
VAR = re.compile(r"\bNERFGRAD_[A-Z][A-Z0-9_]*")


def _dockerfile_env() -> dict[str, str]:
    """NERFGRAD_X=value pairs of the Dockerfile's ENV instructions."""
    return dict(re.findall(r"\b(NERFGRAD_[A-Z0-9_]+)=(\S+)", DOCKERFILE.read_text()))


def test_every_nerfgrad_variable_in_the_deploy_files_is_a_serve_flag() -> None:
    # the variables `nerfgrad serve` reads: its settings table's (nerfgrad.settings); commented examples count too
    known = {env for o in Table.of(ServeConfig).options for env in o.envs}
    used = {(p.relative_to(ROOT).as_posix(), v) for p in DEPLOY_FILES for v in VAR.findall(p.read_text())}
    assert used, "no NERFGRAD_* variables found: the files moved?"
    unknown = sorted((path, v) for path, v in used if v not in known)
    assert not unknown, f"variables that `nerfgrad serve` does not read: {unknown}"


def test_image_defaults_bind_all_interfaces_on_the_exposed_ports() -> None:
    env, text = _dockerfile_env(), DOCKERFILE.read_text()
    assert env["NERFGRAD_HOST"] == "0.0.0.0"  # the CLI's 127.0.0.1 is unreachable from outside a container
    exposed = set(re.search(r"^EXPOSE (.+)$", text, re.M).group(1).split())
    assert exposed == {env["NERFGRAD_HTTP_PORT"], env["NERFGRAD_GRPC_PORT"]}
    deployment = (K8S / "deployment.yaml").read_text()
    assert set(re.findall(r"containerPort: (\d+)", deployment)) == exposed
    assert re.search(r"grpc:\s+port: (\d+)", deployment).group(1) == env["NERFGRAD_GRPC_PORT"]
    assert re.search(r'^USER (\d+)', text, re.M).group(1) == re.search(r"runAsUser: (\d+)", deployment).group(1)


def test_probe_paths_are_routes_of_the_rest_app(scenes_dir: Path) -> None:
    text = DOCKERFILE.read_text()
    healthcheck = text[text.index("\nHEALTHCHECK"):].split("\n\n")[0]
    probes = set(re.findall(r"http://[^/']+(/[a-z]+)", healthcheck))
    probes |= set(re.findall(r"path: (/\S+)", (K8S / "deployment.yaml").read_text()))
    assert {"/readyz", "/healthz"} <= probes
    routes = {getattr(r, "path", None) for r in create_app(GeometryService.from_dir(scenes_dir)).routes}
    assert probes <= routes, f"probed but not served: {sorted(probes - routes)}"


def test_the_image_ships_the_default_scene_and_keeps_the_context_small() -> None:
    text = DOCKERFILE.read_text()
    assert re.search(r"^COPY scenes/ /opt/nerfgrad/scenes/", text, re.M)
    assert _dockerfile_env()["NERFGRAD_SCENES"] == "/opt/nerfgrad/scenes"
    rules = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    assert rules[0] == "*" and "!scenes/" in rules  # an allow-list: what is not named stays out
    allowed = [r for r in rules if r.startswith("!")]
    assert not [r for r in allowed if any(big in r for big in (".venv", "runs", ".git", "reports"))]
