"""The deployment files (Dockerfile, deploy/) agree with the server they deploy.

Why: the image, compose file and Kubernetes manifests configure the server by NERFGRAD_*
variables, probe it on paths and reach it on ports. None of that is exercised by the Python
suite (building and running an image needs Docker: `make docker-smoke`), so a renamed flag or
route would silently break a deployment. These checks are static and need neither Docker nor
the network.

The Kubernetes manifests are also checked the way an API server would: each object against the
schema of one pinned Kubernetes release (kubernetes-validate, which bundles the schemas), strictly,
so a misspelt or misplaced field fails here rather than at `kubectl apply`. The alternatives the
manifests carry as commented-out YAML are checked too, each uncommented in place.
"""

from __future__ import annotations

import copy
import dataclasses
import re
from pathlib import Path
from types import ModuleType
from typing import Any, Callable, Iterator

import pytest
import yaml
from prometheus_client.metrics import MetricWrapperBase

from nerfgrad.serving import metrics
from nerfgrad.api.rest import create_app
from nerfgrad.serving.dataplane import GeometryService
from nerfgrad.server import ServeConfig
from nerfgrad.settings import Table

ROOT = Path(__file__).resolve().parents[1]
DOCKERFILE = ROOT / "Dockerfile"
COMPOSE = ROOT / "deploy" / "docker-compose.yml"
K8S = ROOT / "deploy" / "k8s"
DEPLOY_FILES = [DOCKERFILE, COMPOSE, *sorted(K8S.glob("*.yaml"))]
VAR = re.compile(r"\bNERFGRAD_[A-Z][A-Z0-9_]*")

KUSTOMIZATION = K8S / "kustomization.yaml"
#: The Kubernetes objects: every YAML file of deploy/k8s but the kustomize file, which is not one.
MANIFESTS = sorted(p for p in K8S.glob("*.yaml") if p != KUSTOMIZATION)
#: The Kubernetes release whose API the manifests must satisfy: the newest whose schemas
#: kubernetes-validate 1.37.0 (pyproject's [test] extra) bundles. Raise the two together.
K8S_VERSION = "1.37"
#: The name of the server's container in the Deployment's pod.
SERVER = "nerfgrad"

Obj = dict[str, Any]


def _dockerfile_env() -> dict[str, str]:
    """NERFGRAD_X=value pairs of the Dockerfile's ENV instructions."""
    return dict(re.findall(r"\b(NERFGRAD_[A-Z0-9_]+)=(\S+)", DOCKERFILE.read_text()))


def _documents(text: str) -> list[Obj]:
    """The objects of a YAML file (service.yaml holds two, separated by ---)."""
    return [d for d in yaml.safe_load_all(text) if d]


def _commented_examples(text: str) -> Iterator[tuple[str, str]]:
    """(its label, the text with that example uncommented) for each commented-out list item; the
    label is the value of the item's first key (``# - name: scenes-s3``: scenes-s3).

    Why: the manifests carry alternatives as commented YAML (an object-store init container, a
    queue-depth metric, batching variables). Nothing parses a comment, so a broken example would
    surface only for whoever uncomments it. An example is an indented ``# - ...`` line and the
    comment lines below it that are indented further (``#   ...``); uncommenting drops the ``# ``
    after the indentation, so the item joins the list it sits in. Column-0 comments are the files'
    prose headers, never examples.
    """
    lines = text.splitlines()
    for start, line in enumerate(lines):
        head = re.match(r"( +)# - ", line)
        if not head:
            continue
        indent = head.group(1)
        end = start + 1
        while end < len(lines) and lines[end].startswith(indent + "#   "):
            end += 1
        item = [indent + ln[len(indent) + 2:] for ln in lines[start:end]]
        label = line[head.end():].partition(":")[2].strip() or line[head.end():]
        yield label, "\n".join([*lines[:start], *item, *lines[end:]]) + "\n"


def _variants(path: Path) -> list[Any]:
    """The file as shipped, then once per commented example with that example uncommented."""
    text = path.read_text()
    return [pytest.param(text, id=path.name),
            *(pytest.param(t, id=f"{path.name}:{n}") for n, t in _commented_examples(text))]


def _object(path: Path, kind: str) -> Obj:
    """The one object of ``kind`` in a manifest file, as shipped."""
    (obj,) = [d for d in _documents(path.read_text()) if d["kind"] == kind]
    return obj


def _deployment(text: str | None = None) -> Obj:
    """The Deployment as shipped, or as in a variant of deployment.yaml's text."""
    return _object(K8S / "deployment.yaml", "Deployment") if text is None else _documents(text)[0]


def _pod(deployment: Obj) -> Obj:
    """The pod spec of a Deployment's template."""
    return deployment["spec"]["template"]["spec"]


def _all_containers(pod: Obj) -> list[Obj]:
    """Init containers too: they share the pod's QoS, security and image retagging."""
    return [*pod.get("initContainers", []), *pod["containers"]]


def _server(pod: Obj) -> Obj:
    (server,) = [c for c in pod["containers"] if c["name"] == SERVER]
    return server


def _ports(container: Obj) -> dict[str, int]:
    """A container's ports, name -> number."""
    return {p["name"]: p["containerPort"] for p in container["ports"]}


def _probes(container: Obj) -> dict[str, Obj]:
    """A container's probes, by kind (startupProbe, readinessProbe, livenessProbe)."""
    return {k: v for k, v in container.items() if k.endswith("Probe")}


def _server_env(container: Obj) -> dict[str, str]:
    """The NERFGRAD_* values the server runs with: the image's ENV, overridden by the container's
    literal env values (valueFrom ones, like NERFGRAD_THREADS, are known only in the cluster)."""
    env = _dockerfile_env()
    env.update({e["name"]: e["value"] for e in container.get("env", []) if "value" in e})
    return env


def _names_path(line: str, path: str) -> bool:
    """A command line names this path itself (/scenes in `cp -R /opt/x/. /scenes/`), not merely a
    path that ends in it (/opt/nerfgrad/scenes)."""
    return re.search(r"(?<![\w./-])" + re.escape(path) + r"(?![\w.-])", line) is not None


def _selects(selector: Obj, labels: dict[str, str]) -> bool:
    """A label selector's matchLabels pick pods with these labels (the manifests use no
    matchExpressions: a selector with them is not understood here, so it fails)."""
    return set(selector) == {"matchLabels"} and selector["matchLabels"].items() <= labels.items()


def _exported_metric_names() -> set[str]:
    """The series names the server's /metrics can expose: each metric family's name, with the
    suffixes Prometheus gives counters and histograms."""
    suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_sum", "_count")}
    names: set[str] = set()
    for m in vars(metrics).values():
        if isinstance(m, MetricWrapperBase):
            for family in m.describe():
                names |= {family.name, *(family.name + s for s in suffixes.get(family.type, ()))}
    return names


@pytest.fixture(scope="module")
def kv() -> ModuleType:
    """kubernetes_validate, from the [test] extra (`make venv` installs it)."""
    return pytest.importorskip(
        "kubernetes_validate",
        reason="kubernetes-validate is not installed (pip install -e '.[test]' installs it): "
               "the manifests are not checked against the Kubernetes API schema")


def _validate(kv: ModuleType, obj: Obj) -> str:
    """Validate one object strictly against K8S_VERSION; returns the schema version used.

    Unlike kubernetes-validate's CLI, which only warns, a kind it has no schema for
    (SchemaNotFoundError) fails here: a misspelt kind or apiVersion is an error at apply time.
    """
    return kv.validate(obj, K8S_VERSION, strict=True)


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
    # the image keeps the server's own ports, so that docs, clients and probes all name one pair
    defaults = {f.name: f.default for f in dataclasses.fields(ServeConfig)}
    ports = {"http": int(env["NERFGRAD_HTTP_PORT"]), "grpc": int(env["NERFGRAD_GRPC_PORT"])}
    assert ports == {"http": defaults["http_port"], "grpc": defaults["grpc_port"]}
    exposed = {int(p) for p in re.search(r"^EXPOSE (.+)$", text, re.M).group(1).split()}
    assert exposed == set(ports.values())
    pod = _pod(_deployment())
    server = _server(pod)
    listens = {"http": int(_server_env(server)["NERFGRAD_HTTP_PORT"]),
               "grpc": int(_server_env(server)["NERFGRAD_GRPC_PORT"])}
    assert _ports(server) == listens == ports
    assert re.search(r"^USER (\d+)", text, re.M).group(1) == str(pod["securityContext"]["runAsUser"])


def test_probe_paths_are_routes_of_the_rest_app(scenes_dir: Path) -> None:
    text = DOCKERFILE.read_text()
    healthcheck = text[text.index("\nHEALTHCHECK"):].split("\n\n")[0]
    probes = set(re.findall(r"http://[^/']+(/[a-z]+)", healthcheck))
    deployment = _deployment()
    server = _server(_pod(deployment))
    probes |= {p["httpGet"]["path"] for p in _probes(server).values() if "httpGet" in p}
    assert {"/readyz", "/healthz"} <= probes
    probes.add(deployment["spec"]["template"]["metadata"]["annotations"]["prometheus.io/path"])  # the scrape
    routes = {getattr(r, "path", None) for r in create_app(GeometryService.from_dir(scenes_dir)).routes}
    assert probes <= routes, f"probed but not served: {sorted(probes - routes)}"


def test_probes_and_the_scrape_reach_the_ports_the_server_listens_on() -> None:
    template = _deployment()["spec"]["template"]
    server = _server(template["spec"])
    ports, env = _ports(server), _server_env(server)
    probes = _probes(server)
    assert set(probes) == {"startupProbe", "readinessProbe", "livenessProbe"}
    for kind, probe in probes.items():
        if "httpGet" in probe:  # REST: by name, a name that the container declares for the REST port
            assert probe["httpGet"]["port"] in ports, f"{kind} probes an undeclared port"
            assert ports[probe["httpGet"]["port"]] == int(env["NERFGRAD_HTTP_PORT"]), kind
        else:  # grpc probes take a number: the image's gRPC port, which the container declares
            assert probe["grpc"]["port"] == int(env["NERFGRAD_GRPC_PORT"]) == ports["grpc"], kind
    assert int(template["metadata"]["annotations"]["prometheus.io/port"]) == ports["http"]


def test_services_hpa_and_pdb_point_at_the_deployment() -> None:
    deployment = _deployment()
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    pod = _pod(deployment)
    ports = _ports(_server(pod))
    assert _selects(deployment["spec"]["selector"], labels)
    for spread in pod["topologySpreadConstraints"]:
        assert _selects(spread["labelSelector"], labels)
    services = _documents((K8S / "service.yaml").read_text())
    assert {s["kind"] for s in services} == {"Service"} and len(services) == 2
    for service in services:
        assert service["spec"]["selector"].items() <= labels.items(), service["metadata"]["name"]
        for port in service["spec"]["ports"]:  # by name, so a renumbered container port follows
            assert port["targetPort"] in ports, (service["metadata"]["name"], port)
    target = _object(K8S / "hpa.yaml", "HorizontalPodAutoscaler")["spec"]["scaleTargetRef"]
    assert target == {"apiVersion": deployment["apiVersion"], "kind": "Deployment",
                      "name": deployment["metadata"]["name"]}
    assert _selects(_object(K8S / "pdb.yaml", "PodDisruptionBudget")["spec"]["selector"], labels)


def test_the_kustomization_applies_every_manifest_and_retags_every_image() -> None:
    kustomization = yaml.safe_load(KUSTOMIZATION.read_text())
    assert kustomization["kind"] == "Kustomization"
    resources = kustomization["resources"]
    assert sorted(resources) == sorted({*resources}) == [p.name for p in MANIFESTS]
    # images: retags by name, so a container whose image it does not name would keep nerfgrad:latest
    retagged = {i["name"] for i in kustomization["images"]}
    used = {c["image"].rsplit(":", 1)[0] for c in _all_containers(_pod(_deployment()))}
    assert used <= retagged


@pytest.mark.parametrize("text", [v for p in MANIFESTS for v in _variants(p)])
def test_manifests_satisfy_the_kubernetes_api_schema(kv: ModuleType, text: str) -> None:
    objects = _documents(text)
    assert objects
    for obj in objects:
        assert _validate(kv, obj) == K8S_VERSION  # not an older schema that validate() fell back to


def _set(path: str, value: Any) -> Callable[[Obj], None]:
    """A change to a Deployment: the field at a dotted path (list indices as numbers) set to value."""
    *parents, last = [int(k) if k.isdigit() else k for k in path.split(".")]

    def change(obj: Obj) -> None:
        for key in parents:
            obj = obj[key]
        obj[last] = value
    return change


_C = "spec.template.spec.containers.0"


@pytest.mark.parametrize(("change", "error"), [
    pytest.param(_set(f"{_C}.volumeMount", []), "ValidationError", id="unknown-field"),
    pytest.param(_set(f"{_C}.securityContext.readOnlyRootFS", True), "ValidationError", id="misspelt-field"),
    pytest.param(_set("spec.replicas", "2"), "ValidationError", id="wrong-type"),
    pytest.param(_set(f"{_C}.readinessProbe.grpc.port", "grpc"), "ValidationError", id="named-grpc-port"),
    pytest.param(_set("spec.template.spec.initContainers.0.name", None), "ValidationError", id="null-name"),
    pytest.param(_set("kind", "Deploymnet"), "SchemaNotFoundError", id="unknown-kind"),
])
def test_the_schema_check_fails_a_broken_manifest(kv: ModuleType, change: Callable[[Obj], None],
                                                  error: str) -> None:
    # the shipped file passes (test above), so each failure is the one change's
    broken = copy.deepcopy(_deployment())
    change(broken)
    with pytest.raises(getattr(kv, error)):
        _validate(kv, broken)


DEPLOYMENTS = _variants(K8S / "deployment.yaml")


@pytest.mark.parametrize("text", DEPLOYMENTS)
def test_scenes_are_an_emptydir_that_an_init_container_fills(text: str) -> None:
    pod = _pod(_deployment(text))
    server = _server(pod)
    scenes = _server_env(server)["NERFGRAD_SCENES"]
    (mount,) = [m for m in server["volumeMounts"] if m["mountPath"] == scenes]
    assert mount.get("readOnly") is True  # the server only reads scenes
    (volume,) = [v for v in pod["volumes"] if v["name"] == mount["name"]]
    assert "emptyDir" in volume
    writers = {c["name"]: m["mountPath"] for c in pod.get("initContainers", [])
               for m in c.get("volumeMounts", []) if m["name"] == volume["name"] and not m.get("readOnly")}
    assert writers, "nothing fills the scenes volume"
    for container in pod["initContainers"]:
        if container["name"] in writers:  # it writes where it mounts the volume
            line = " ".join(container.get("command", []) + container.get("args", []))
            assert _names_path(line, writers[container["name"]]), container["name"]


def test_by_default_the_init_container_copies_the_images_own_scenes() -> None:
    pod = _pod(_deployment())
    server = _server(pod)
    (init,) = pod["initContainers"]
    assert init["image"] == server["image"]
    (mount,) = init["volumeMounts"]
    # -R, not -a: as a non-root user, cp -a fails (exit 1) to preserve the times of the volume's
    # root, which root owns
    assert init["command"] == ["cp", "-R", _server_env(server)["NERFGRAD_SCENES"] + "/.", mount["mountPath"] + "/"]


def test_the_manifests_carry_their_commented_alternatives() -> None:
    """The examples the other tests check are there: a silent miss by _commented_examples would
    leave them unchecked."""
    inits = {c["name"]: c for _, t in _commented_examples((K8S / "deployment.yaml").read_text())
             for c in _pod(_deployment(t)).get("initContainers", [])}
    assert {"scenes", "scenes-s3", "scenes-sync"} <= set(inits)
    sidecar = inits["scenes-sync"]  # a native sidecar that the server waits for
    assert sidecar["restartPolicy"] == "Always" and "startupProbe" in sidecar
    hpa_metrics = [m for _, t in _commented_examples((K8S / "hpa.yaml").read_text())
                   for m in _documents(t)[0]["spec"]["metrics"]]
    assert {m["pods"]["metric"]["name"] for m in hpa_metrics if m["type"] == "Pods"} == {"nerfgrad_queue_requests"}


@pytest.mark.parametrize("text", DEPLOYMENTS)
def test_every_container_is_locked_down_and_guaranteed(text: str) -> None:
    pod = _pod(_deployment(text))
    assert pod["securityContext"]["runAsNonRoot"] is True
    containers = _all_containers(pod)
    assert len({c["name"] for c in containers}) == len(containers)
    volumes = {v["name"] for v in pod["volumes"]}
    for c in containers:
        sc = c["securityContext"]
        assert (sc["allowPrivilegeEscalation"], sc["readOnlyRootFilesystem"], sc["capabilities"]) == \
               (False, True, {"drop": ["ALL"]}), c["name"]
        # Guaranteed QoS (deployment.yaml's claim) needs requests == limits in every container, init ones too
        resources = c["resources"]
        assert resources["requests"] == resources["limits"] and {"cpu", "memory"} <= set(resources["limits"]), c["name"]
        assert {m["name"] for m in c.get("volumeMounts", [])} <= volumes, c["name"]


def test_the_hpa_scales_on_cpu_with_spinning_off() -> None:
    # busy-polling burns CPU while idle, which the HPA would read as load
    hpa_metrics = _object(K8S / "hpa.yaml", "HorizontalPodAutoscaler")["spec"]["metrics"]
    assert [m["resource"]["name"] for m in hpa_metrics if m["type"] == "Resource"] == ["cpu"]
    assert _server_env(_server(_pod(_deployment())))["NERFGRAD_SPIN_US"] == "0"


def test_metric_names_in_the_manifests_are_exported() -> None:
    # hpa.yaml's queue-depth example names the gauge; a renamed metric would make it scale on nothing
    named = {n for p in K8S.glob("*.yaml") for n in re.findall(r"\bnerfgrad_[a-z0-9_]+", p.read_text())}
    assert named, "no metric names found: the files moved?"
    assert named <= _exported_metric_names(), f"not exported: {sorted(named - _exported_metric_names())}"


def test_the_image_ships_the_default_scene_and_keeps_the_context_small() -> None:
    text = DOCKERFILE.read_text()
    assert re.search(r"^COPY scenes/ /opt/nerfgrad/scenes/", text, re.M)
    assert _dockerfile_env()["NERFGRAD_SCENES"] == "/opt/nerfgrad/scenes"
    rules = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
             if ln.strip() and not ln.lstrip().startswith("#")]
    assert rules[0] == "*" and "!scenes/" in rules  # an allow-list: what is not named stays out
    allowed = [r for r in rules if r.startswith("!")]
    assert not [r for r in allowed if any(big in r for big in (".venv", "runs", ".git", "reports"))]


# --- replicas behind nginx (compose profile "scale") --------------------------------------------

NGINX_TEMPLATE = ROOT / "deploy" / "nginx" / "nerfgrad.conf.template"


def test_the_compose_balancer_fills_every_placeholder_of_the_nginx_template() -> None:
    """The balancer renders deploy/nginx's template with envsubst: every ${LB_*} it holds must be
    set (an unset one stays as text and nginx refuses to start), and it reaches the replicas on
    the ports the image serves."""
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    lb, replica = services["balancer"], services["nerfgrad-replica"]
    assert lb["profiles"] == replica["profiles"] == ["scale"]
    placeholders = set(re.findall(r"\$\{(LB_[A-Z_]+)\}", NGINX_TEMPLATE.read_text()))
    assert placeholders == set(lb["environment"]), placeholders ^ set(lb["environment"])
    mount = next(v for v in lb["volumes"] if "nerfgrad.conf.template" in v)
    assert (COMPOSE.parent / mount.split(":")[0]).resolve() == NGINX_TEMPLATE
    env = _dockerfile_env()
    assert f"nerfgrad-replica:{env['NERFGRAD_HTTP_PORT']} " in lb["environment"]["LB_REST_SERVERS"]
    assert f"nerfgrad-replica:{env['NERFGRAD_GRPC_PORT']} " in lb["environment"]["LB_GRPC_SERVERS"]
    assert lb["depends_on"]["nerfgrad-replica"]["condition"] == "service_healthy"  # /readyz, the image's HEALTHCHECK
