"""What the Docker image installs runs every command it lists.

No Docker daemon is needed: the image's package is the files of ``service/`` that the build
context admits (.dockerignore, applied with Docker's rules), and its third-party requirements are
deploy/image_requirements.py's list, which the Dockerfile installs. A subprocess imports the
package from a copy of exactly those files and runs ``nerfgrad <command> --help`` for every
command that ``nerfgrad --help`` lists; then every distribution it loaded must be one the image
installs. This is the check that would have caught the image without ``nerfgrad.build``.
"""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


# --- the build context: .dockerignore with Docker's matching rules ------------------------------

def _pattern(rule: str) -> re.Pattern[str]:
    """Docker's pattern syntax (Go's filepath.Match plus ``**``) as a regex over slash paths; a
    rule that matches a folder matches everything inside it."""
    out, i = "", 0
    while i < len(rule):
        if rule.startswith("**", i):
            out += ".*"
            i += 2
            if rule.startswith("/", i):  # "**/x" also matches "x" at the top
                out = out[:-2] + "(?:.*/)?"
                i += 1
        elif rule[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif rule[i] == "?":
            out, i = out + "[^/]", i + 1
        else:
            out, i = out + re.escape(rule[i]), i + 1
    return re.compile(f"{out}(?:/.*)?")


def _rules() -> list[tuple[bool, re.Pattern[str]]]:
    rules = []
    for line in (ROOT / ".dockerignore").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        keep = line.startswith("!")
        rules.append((keep, _pattern(line.lstrip("!").strip("/"))))
    return rules


def in_context(path: str, rules: list[tuple[bool, re.Pattern[str]]]) -> bool:
    """Whether ``path`` (relative, slash-separated) is in the build context: the last rule that
    matches decides, and a path no rule matches is in."""
    inside = True
    for keep, pat in rules:
        if pat.fullmatch(path):
            inside = keep
    return inside


def _tracked() -> list[str]:
    out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    if out.returncode != 0:
        pytest.skip(f"not a git checkout: {out.stderr.strip()}")
    return out.stdout.splitlines()


def test_the_context_rules_follow_docker() -> None:
    rules = [(False, _pattern("*")), (True, _pattern("service")), (False, _pattern("**/__pycache__")),
             (False, _pattern("service/build"))]
    assert in_context("service/nerfgrad/pipeline/build.py", rules)
    assert not in_context("service/nerfgrad/__pycache__/x.pyc", rules)
    assert not in_context("service/build/lib/nerfgrad/x.py", rules)
    assert not in_context("tests/test_image.py", rules)
    # the rule that dropped the pipeline from the image: any folder named build, at any depth
    assert not in_context("service/nerfgrad/build/bake.py", rules + [(False, _pattern("**/build"))])


def test_every_module_of_the_package_is_in_the_build_context() -> None:
    rules = _rules()
    package = [p for p in _tracked() if p.startswith("service/nerfgrad/") and p.endswith(".py")]
    assert len(package) > 50, package
    left_out = [p for p in package if not in_context(p, rules)]
    assert left_out == [], f".dockerignore keeps these out of the image: {left_out}"
    assert in_context("deploy/image_requirements.py", rules)  # the Dockerfile runs it


# --- the image's requirements -------------------------------------------------------------------

def _image_requirements() -> list[str]:
    spec = importlib.util.spec_from_file_location("_image_requirements", ROOT / "deploy" / "image_requirements.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.requirements(ROOT / "pyproject.toml")


def _name(req: str) -> str:
    return re.split(r"[\s<>=!~;\[(]", req.strip(), maxsplit=1)[0].lower().replace("_", "-")


def _closure(names: set[str]) -> set[str]:
    """The distributions ``names`` pull in, through their installed metadata (requirements under
    an ``extra`` marker left out, as a plain install leaves them)."""
    from importlib import metadata

    todo, seen = list(names), set()
    while todo:
        n = todo.pop()
        if n in seen:
            continue
        seen.add(n)
        try:
            reqs = metadata.requires(n) or []
        except metadata.PackageNotFoundError:
            continue
        todo += [_name(r) for r in reqs if "extra ==" not in r and "extra==" not in r]
    return seen


def test_the_image_installs_the_pipeline_extra_and_the_dockerfile_uses_the_list() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = {_name(r) for r in _image_requirements()}
    assert {_name(r) for r in project["dependencies"]} <= reqs
    assert {"tqdm", "pillow", "matplotlib"} <= reqs
    assert not {"tqdm", "pillow", "matplotlib"} & {_name(r) for r in project["dependencies"]}, \
        "the serving dependencies carry the pipeline's libraries"
    assert "deploy/image_requirements.py" in (ROOT / "Dockerfile").read_text()


_RUNNER = r"""
import contextlib, io, json, sys
import nerfgrad
from nerfgrad.cli import COMMANDS, main
results = {}
for words in sorted(COMMANDS):
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            rc = main([*words.split(), "--help"])
    except SystemExit as e:  # argparse's --help exits 0
        rc = e.code
    except BaseException as e:  # noqa: BLE001 - the answer is the traceback's last line
        rc, out = repr(e), io.StringIO(repr(e))
    results[words] = [rc, out.getvalue()[:400]]
print(json.dumps({"file": nerfgrad.__file__, "results": results}))
"""


@pytest.fixture(scope="module")
def image_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Every command's --help, run from a copy of the files the image installs."""
    rules, site = _rules(), tmp_path_factory.mktemp("image") / "site"
    for p in _tracked():
        if p.startswith("service/nerfgrad/") and in_context(p, rules):
            dest = site / Path(p).relative_to("service")
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / p, dest)
    # PYTHONPATH first: the copy shadows the editable checkout, so a module the image lacks is
    # missing here too; -P keeps the working directory off sys.path
    env = {"PYTHONPATH": str(site), "PATH": "/usr/bin:/bin", "MPLBACKEND": "Agg", "HOME": str(site.parent)}
    out = subprocess.run([sys.executable, "-P", "-c", _RUNNER], capture_output=True, text=True, timeout=300,
                         env=env, cwd=site)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow  # a fresh interpreter that imports torch and every command
def test_every_listed_command_answers_help_from_what_the_image_installs(image_run: dict) -> None:
    assert Path(image_run["file"]).parts[-3:-1] == ("site", "nerfgrad"), image_run["file"]
    from nerfgrad.cli import COMMANDS

    assert set(image_run["results"]) == set(COMMANDS)
    failed = {c: r for c, r in image_run["results"].items() if r[0] != 0}
    assert failed == {}, failed
    for words, (_, text) in image_run["results"].items():
        assert "usage:" in text.lower(), (words, text)


def _third_party(modules: list[str]) -> dict[str, set[str]]:
    """distribution -> the package's modules (of ``modules``) that import it, read from their
    source, imports inside functions included. Libraries' own optional imports (torch.hub trying
    tqdm, numba trying yaml) are theirs, not ours, and are not counted."""
    import ast
    from importlib import metadata

    dists = metadata.packages_distributions()
    src = ROOT / "service"
    out: dict[str, set[str]] = {}
    for name in modules:
        path = src / Path(*name.split("."))
        path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            tops = ([a.name.split(".")[0] for a in node.names] if isinstance(node, ast.Import) else
                    [(node.module or "").split(".")[0]] if isinstance(node, ast.ImportFrom) and not node.level else [])
            for top in tops:
                if top in sys.stdlib_module_names or top in ("nerfgrad", "__future__", ""):
                    continue
                for d in dists.get(top, [top]):
                    out.setdefault(_name(d), set()).add(name)
    return out


def _package_modules() -> list[str]:
    src = ROOT / "service"
    return sorted(".".join(p.relative_to(src).with_suffix("").parts).removesuffix(".__init__")
                  for p in (src / "nerfgrad").rglob("*.py"))


def test_every_library_the_package_imports_is_one_the_image_installs() -> None:
    installed = _closure({_name(r) for r in _image_requirements()} | {"nerfgrad-client"})
    used = _third_party(_package_modules())
    assert {"torch", "fastapi", "matplotlib", "tqdm", "pillow"} <= set(used), sorted(used)  # the scan sees them
    missing = {d: sorted(m) for d, m in used.items() if d not in installed}
    assert missing == {}, f"imported by the package but not installed in the image: {missing}"


@pytest.mark.slow  # a fresh interpreter that imports the server
def test_serving_imports_only_the_serving_dependencies() -> None:
    """The pipeline extra is optional for a server: the modules serving loads import only the
    project's dependencies."""
    code = ("import sys, nerfgrad.server, nerfgrad.api.rest, nerfgrad.api.grpc, nerfgrad.cli; "
            "print(sorted(m for m in sys.modules if m == 'nerfgrad' or m.startswith('nerfgrad.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    loaded = json.loads(out.stdout.strip().splitlines()[-1].replace("'", '"'))
    assert "nerfgrad.serving.dataplane" in loaded
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    serving = _closure({_name(r) for r in project["dependencies"]} | {"nerfgrad-client"})
    used = _third_party(loaded)
    missing = {d: sorted(m) for d, m in used.items() if d not in serving}
    assert missing == {}, f"serving imports what a serving-only install lacks: {missing}"
