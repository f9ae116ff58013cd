"""The package's import graph, checked: it points one way, with no cycle, and serving never
imports a trainer (docs/architecture.md).

The graph is read from the source with ``ast``, every ``import`` and ``from ... import`` of every
module under service/nerfgrad, those inside functions included (a lazy import is still a
dependency; hiding one in a function is how a cycle gets dodged rather than removed). Importing
``a.b.c`` also runs the ``__init__`` of ``a`` and ``a.b``, so those count as imported too.
Imports by string (cli's command table, server's side servers, resolved with importlib) are not
in the graph: they are late bindings chosen at run time, not a module's dependencies.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from functools import lru_cache
from pathlib import Path

import pytest

SOURCE = Path(__file__).resolve().parents[1] / "service"
PACKAGE = "nerfgrad"

#: What serving loads: the scene loader, the engine, validation, batching, the data plane,
#: metrics, the server, both adapters and the motion requests.
#: The layers, bottom to top. A module may import its own group and any group of a lower layer,
#: nothing above it and no other group of its own layer (serving and the pipeline know nothing of
#: each other; neither do the API and the evaluation). docs/architecture.md draws the same picture.
LAYERS: tuple[tuple[tuple[str, ...], ...], ...] = (
    (("nerfgrad", "nerfgrad.settings", "nerfgrad.provenance", "nerfgrad.evidence", "nerfgrad.compiled",
      "nerfgrad.model"),),
    (("nerfgrad.motion",), ("nerfgrad.groundtruth",), ("nerfgrad.obstacles",)),
    (("nerfgrad.scene", "nerfgrad.engine", "nerfgrad.validation", "nerfgrad.table"),),
    (("nerfgrad.serving",), ("nerfgrad.pipeline",)),
    (("nerfgrad.api",), ("nerfgrad.evaluation",)),
    (("nerfgrad.server",), ("nerfgrad.commands",)),
    (("nerfgrad.cli", "nerfgrad.__main__"),),
)

#: What serving loads: the scene loader, the engine, validation, the serving components, the
#: adapters and the server.
SERVING = ("nerfgrad.scene", "nerfgrad.engine", "nerfgrad.validation", "nerfgrad.serving", "nerfgrad.api",
           "nerfgrad.server")
TRAINERS = ("nerfgrad.pipeline.training", "nerfgrad.pipeline.stages", "nerfgrad.pipeline.bake",
            "nerfgrad.pipeline.nerf.train")


def _group(module: str) -> tuple[int, int]:
    """(layer, group) of ``module``: the most specific prefix wins ("nerfgrad" is the package's
    own __init__ only)."""
    best: tuple[int, int, int] | None = None
    for li, layer in enumerate(LAYERS):
        for gi, group in enumerate(layer):
            for prefix in group:
                hit = module == prefix if prefix == "nerfgrad" else _within(module, prefix)
                if hit and (best is None or len(prefix) > best[2]):
                    best = (li, gi, len(prefix))
    assert best is not None, f"{module} is in no layer: add it to LAYERS in tests/test_architecture.py"
    return best[0], best[1]


def _within(module: str, prefixes: tuple[str, ...] | str) -> bool:
    """``module`` is one of ``prefixes`` or inside one of them (a package prefix covers its modules)."""
    prefixes = (prefixes,) if isinstance(prefixes, str) else prefixes
    return any(module == p or module.startswith(p + ".") for p in prefixes)


@lru_cache(maxsize=1)
def _modules() -> dict[str, tuple[Path, bool]]:
    """Every module of the package: dotted name -> (file, is a package __init__)."""
    out = {}
    for path in sorted((SOURCE / PACKAGE).rglob("*.py")):
        parts = list(path.relative_to(SOURCE).with_suffix("").parts)
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def _imports_of(name: str) -> set[str]:
    """The package's modules that ``name`` imports as written (anywhere in its body)."""
    mods = _modules()
    path, is_pkg = mods[name]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from the module's own package upwards
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            # "from a import b" imports the module a.b where there is one, else the name b of a
            found.update(f"{module}.{a.name}" if f"{module}.{a.name}" in mods else module for a in node.names)
    return {m for m in found if _within(m, PACKAGE)}


@lru_cache(maxsize=1)
def _direct() -> dict[str, frozenset[str]]:
    """module -> the package's modules it imports as written (the layering rules read these)."""
    return {name: frozenset(_imports_of(name) - {name}) for name in _modules()}


@lru_cache(maxsize=1)
def _graph() -> dict[str, frozenset[str]]:
    """module -> everything its imports execute: what it names, plus the packages around what it
    names (except its own, which are running already when it runs)."""
    graph = {}
    for name, targets in _direct().items():
        own = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 1)}
        edges = set(targets)
        for t in targets:
            edges.update(".".join(t.split(".")[:i]) for i in range(1, t.count(".") + 1))
        graph[name] = frozenset(edges - own - {name})
    return graph


def _cycle(graph: dict[str, frozenset[str]]) -> list[str] | None:
    """One import cycle of ``graph`` as [a, b, ..., a], or None (depth-first, colouring the nodes)."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)) is not None:
                return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (found := visit(start)) is not None:
            return found
    return None


def _closure(name: str) -> dict[str, list[str]]:
    """Every module that importing ``name`` loads, each with the import chain that loads it."""
    graph = _graph()
    chains = {name: [name]}
    todo = [name]
    while todo:
        node = todo.pop()
        for nxt in graph.get(node, ()):
            if nxt not in chains:
                chains[nxt] = chains[node] + [nxt]
                todo.append(nxt)
    return chains


def _violations(who: tuple[str, ...] | str, allowed, transitive: bool = False) -> list[str]:
    """Imports of the modules in ``who`` that ``allowed(target)`` refuses (with their chains when
    ``transitive``). No module is exempt: the cli, the one module that reaches every layer, does
    so by string (its command table), which the graph leaves out on purpose."""
    bad = []
    for name in sorted(m for m in _modules() if _within(m, who)):
        if transitive:
            bad += [" -> ".join(chain) for t, chain in sorted(_closure(name).items()) if not allowed(t)]
        else:
            bad += [f"{name} -> {t}" for t in sorted(_direct()[name]) if not allowed(t)]
    return bad


# --- the graph itself --------------------------------------------------------------------------

def test_the_graph_is_read_from_every_module() -> None:
    """A guard for the checks below: they see the modules and the imports that are really there,
    lazy ones included."""
    mods, direct = _modules(), _direct()
    assert {"nerfgrad.server", "nerfgrad.motion.rmp", "nerfgrad.model.head", "nerfgrad.pipeline.stages",
            "nerfgrad.serving.dataplane", "nerfgrad.api.rest.routes", "nerfgrad.commands.build"} <= set(mods)
    assert "nerfgrad.serving.motion" in direct["nerfgrad.serving.dataplane"]
    assert "nerfgrad.model.nerf" in direct["nerfgrad.model.head"]
    assert "nerfgrad.pipeline.stages" in direct["nerfgrad.evaluation.planning"]  # imported inside a function
    assert "nerfgrad.motion" in _graph()["nerfgrad.scene"]  # the package around motion.rmp
    assert _cycle({"a": frozenset({"b"}), "b": frozenset({"c"}), "c": frozenset({"a"})}) == ["a", "b", "c", "a"]
    assert _cycle({"a": frozenset({"b"}), "b": frozenset()}) is None


def test_the_import_graph_has_no_cycle() -> None:
    cycle = _cycle(_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


# --- layering ------------------------------------------------------------------------------------

def _upward(module: str, target: str) -> bool:
    """An import that runs up the layers, or sideways into another group of the same layer."""
    (ml, mg), (tl, tg) = _group(module), _group(target)
    return tl > ml or (tl == ml and tg != mg)


def test_every_module_is_in_a_layer() -> None:
    for name in _modules():
        _group(name)


def test_no_import_runs_up_the_layers() -> None:
    """Every import of every module, packages around its targets included (importing
    nerfgrad.serving.motion runs nerfgrad.serving's __init__ too)."""
    bad = [f"{m} -> {t}" for m, targets in sorted(_graph().items()) for t in sorted(targets) if _upward(m, t)]
    assert bad == []


def test_the_layer_rule_catches_an_import_back_up() -> None:
    """The rule itself: motion importing serving, the pipeline importing the evaluation (a peer),
    and the core importing the API are refused; the API importing the data plane is not."""
    assert _upward("nerfgrad.motion.rmp", "nerfgrad.serving.batching")
    assert _upward("nerfgrad.pipeline.build", "nerfgrad.evaluation.planning")
    assert _upward("nerfgrad.scene", "nerfgrad.api.errors")
    assert not _upward("nerfgrad.api.grpc", "nerfgrad.serving.dataplane")
    assert not _upward("nerfgrad.commands.build", "nerfgrad.evaluation.planning")


def test_the_model_imports_nothing_else_of_the_package() -> None:
    """nerfgrad.model is what every other layer builds on: it depends on none of them."""
    assert _violations("nerfgrad.model", lambda t: _within(t, "nerfgrad.model")) == []


def test_the_motion_math_imports_only_the_model() -> None:
    """rmp (the policy math) and guide (the path follower) know nothing of a service: the data
    plane maps their ValueErrors to request errors, never the other way round."""
    assert _violations("nerfgrad.motion", lambda t: _within(t, ("nerfgrad.model", "nerfgrad.motion"))) == []


def test_serving_never_loads_the_pipeline_or_the_evaluation() -> None:
    """Transitively: nothing a served request can reach trains or evaluates."""
    forbidden = ("nerfgrad.pipeline", "nerfgrad.evaluation", "nerfgrad.commands")
    assert _violations(SERVING, lambda t: not _within(t, forbidden), transitive=True) == []


def test_no_module_starts_the_cli_in_a_subprocess() -> None:
    """A subprocess of ``nerfgrad.cli`` is an import in disguise (it dodged the layer rule once:
    the build ran eval-planning that way). Commands that need two layers live in nerfgrad.commands."""
    for name, (path, _) in _modules().items():
        text = path.read_text()
        assert '"nerfgrad.cli"' not in text and "'nerfgrad.cli'" not in text, f"{name} starts the CLI by name"


def test_the_server_imports_only_the_clients_public_modules() -> None:
    """The wire contract is nerfgrad_client.proto and nerfgrad_client.wire, public modules; a
    private one (_retry, ...) may change under the server without notice."""
    for name, (path, _) in _modules().items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            private = [n for n in names if n.startswith("nerfgrad_client.") and
                       any(part.startswith("_") for part in n.split(".")[1:])]
            assert not private, f"{name} imports {private}"


# --- what really gets loaded ------------------------------------------------------------------

@pytest.mark.slow  # a fresh interpreter that imports the server
def test_the_server_imports_no_trainer() -> None:
    code = ("import sys, nerfgrad.server, nerfgrad.api.rest, nerfgrad.api.grpc, nerfgrad.serving.motion; "
            f"print(sorted(m for m in {TRAINERS!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"serving imported trainer modules: {out.stdout.strip()}"


def test_the_package_never_imports_the_repository_tools_or_benchmarks() -> None:
    """tools/ (procedural environments) and bench/ sit beside the package: an installed nerfgrad,
    e.g. in the Docker image, has neither."""
    for name, (path, _) in _modules().items():
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                     [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            bad = [n for n in names if _within(n, ("tools", "bench"))]
            assert not bad, f"{name} imports {bad}"
