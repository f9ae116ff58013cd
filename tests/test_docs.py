"""The user-facing documents hold together: every relative link resolves, and none names a path
outside the repository.

Why: the README and docs/ are what a newcomer reads first, and a link to a file that is not in
the checkout, or a path that exists only on the machine a document was written on (a sibling
``../shared`` folder, ``/work/...``), is a dead end for every other reader. Pure file reading:
fast, no network.

The rules:

- A markdown link ``[text](target)`` or ``[ref]: target`` with a relative target must name a
  file or folder inside the repository, resolved from the document's own folder; with
  ``#anchor``, a markdown target must have a heading of that slug (GitHub's rule). Links inside
  code (fenced, indented or inline) are text, not links, and are not followed.
- Anywhere in a document, code included: a ``../`` path, resolved from the document's folder,
  must name something that exists inside the repository; an absolute path under a machine-local root (``/work``,
  ``/home``, ``/tmp``, ``/opt``, ``~/`` ...) is allowed only where it is a path inside the
  container image, i.e. one the repository's Dockerfile itself names (``/opt/nerfgrad/scenes``).
"""

from __future__ import annotations

import re
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parents[1]


def documents() -> list[Path]:
    """README.md, docs/, the client's README and the other user-facing markdown files."""
    docs = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), ROOT / "clients" / "python" / "README.md",
            *sorted((ROOT / "deploy").rglob("*.md")), *sorted((ROOT / "reports").glob("*.md"))]
    return [d for d in docs if d.is_file()]


_FENCE = re.compile(r"^\s*(```|~~~)")
_INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1")
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\[\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_REF_DEF = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
_HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
_EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")  # http:, https:, mailto:, ...

#: ``../`` paths anywhere in the text, and absolute paths under machine-local roots.
_UP_PATH = re.compile(r"(?<![\w.])((?:\.\./)+[^\s)\]`'\",;:*<>|]*)")
_LOCAL_ROOT = re.compile(r"(?<![\w.:/~$-])(/(?:work|home|root|mnt|tmp|opt|srv|scratch|data|Users|media|var)/"
                         r"[^\s)\]`'\",;:*<>|]*)")
_HOME = re.compile(r"(?<![\w/])(~/[^\s)\]`'\",;:*<>|]*)")


def prose_lines(text: str) -> list[str]:
    """The lines of a markdown text with code removed: fenced and indented blocks become empty
    lines (so line numbers stay right), inline code spans are blanked out."""
    out: list[str] = []
    fenced, prev_blank_or_code = False, True
    for line in text.splitlines():
        if _FENCE.match(line):
            fenced = not fenced
            out.append("")
            continue
        if fenced:
            out.append("")
            continue
        indented = bool(re.match(r"^( {4}|\t)", line)) and line.strip() != ""
        if indented and prev_blank_or_code:
            out.append("")  # an indented code block (prev_blank_or_code stays True)
            continue
        prev_blank_or_code = line.strip() == ""
        out.append(_INLINE_CODE.sub(lambda m: " " * len(m.group(0)), line))
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: the rendered text, lower case, punctuation dropped, spaces
    to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link's text
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(text: str) -> set[str]:
    """Every heading anchor of a markdown text (repeated headings get -1, -2, ... as on GitHub)."""
    seen: dict[str, int] = {}
    out: set[str] = set()
    for line, prose in zip(text.splitlines(), prose_lines(text)):
        m = _HEADING.match(line) if prose.strip() else None  # a heading outside code, its inline code kept
        if not m:
            continue
        s = slug(m.group(2))
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def links(text: str) -> list[tuple[int, str]]:
    """(line number, target) of every markdown link and reference definition outside code."""
    found: list[tuple[int, str]] = []
    for i, line in enumerate(prose_lines(text), 1):
        found += [(i, m.group(1)) for m in _LINK.finditer(line)]
        m = _REF_DEF.match(line)
        if m:
            found.append((i, m.group(1)))
    return found


def _inside(path: Path) -> bool:
    try:
        path.resolve().relative_to(ROOT)
    except ValueError:
        return False
    return True


def broken_links(doc: Path, text: str | None = None) -> list[str]:
    """What is wrong with ``doc``'s relative links (``text``: its content, default the file's)."""
    text = doc.read_text(encoding="utf-8") if text is None else text
    problems = []
    for line, target in links(text):
        if _EXTERNAL.match(target):
            continue
        path_part, _, anchor = target.partition("#")
        dest = (doc.parent / unquote(path_part)).resolve() if path_part else doc.resolve()
        where = f"{doc.relative_to(ROOT)}:{line}: [..]({target})"
        if not _inside(dest):
            problems.append(f"{where} points outside the repository")
        elif path_part and not dest.exists():
            problems.append(f"{where}: no such file {dest.relative_to(ROOT)}")
        elif anchor and dest.suffix == ".md" and unquote(anchor).lower() not in anchors(
                text if dest == doc.resolve() else dest.read_text(encoding="utf-8")):
            problems.append(f"{where}: {dest.relative_to(ROOT)} has no heading #{anchor}")
    return problems


def container_paths() -> str:
    """The text in which the container image's own paths are named: the Dockerfile."""
    dockerfile = ROOT / "Dockerfile"
    return dockerfile.read_text(encoding="utf-8") if dockerfile.is_file() else ""


def outside_paths(doc: Path, text: str | None = None, allowed: str | None = None) -> list[str]:
    """Paths in ``doc`` (code included) that lead outside the repository."""
    text = doc.read_text(encoding="utf-8") if text is None else text
    allowed = container_paths() if allowed is None else allowed
    problems = []
    for i, line in enumerate(text.splitlines(), 1):
        where = f"{doc.relative_to(ROOT)}:{i}"
        for m in _UP_PATH.finditer(line):
            up = doc.parent / unquote(m.group(1).partition("#")[0]).rstrip(".")
            if not (_inside(up) and up.exists()):
                problems.append(f"{where}: {m.group(1)!r} is not a path in the repository")
        for m in _LOCAL_ROOT.finditer(line):
            p = m.group(1).rstrip("./")
            if p not in allowed:
                problems.append(f"{where}: {m.group(1)!r} is a path on some machine, not in the repository")
        for m in _HOME.finditer(line):
            problems.append(f"{where}: {m.group(1)!r} is a path in someone's home directory")
    return problems


DOCS = documents()


def test_the_documents_are_found() -> None:
    names = {d.relative_to(ROOT).as_posix() for d in DOCS}
    assert {"README.md", "clients/python/README.md"} <= names
    assert any(n.startswith("docs/") for n in names), "docs/ holds no markdown files"


def test_every_doc_is_linked_from_the_readme() -> None:
    readme = ROOT / "README.md"
    linked = {(readme.parent / t.partition("#")[0]).resolve() for _, t in links(readme.read_text(encoding="utf-8"))
              if not _EXTERNAL.match(t) and t.partition("#")[0]}
    orphans = [d.relative_to(ROOT).as_posix() for d in sorted((ROOT / "docs").glob("*.md")) if d.resolve() not in linked]
    assert not orphans, f"docs the README does not link to: {orphans}"


def test_every_decision_record_is_in_the_index() -> None:
    """docs/decisions/NNNN-title.md: each one listed in docs/decisions/README.md, with the four sections."""
    folder = ROOT / "docs" / "decisions"
    index = folder / "README.md"
    linked = {(folder / t.partition("#")[0]).resolve() for _, t in links(index.read_text(encoding="utf-8"))
              if not _EXTERNAL.match(t)}
    records = sorted(folder.glob("[0-9][0-9][0-9][0-9]-*.md"))
    assert records, "docs/decisions/ holds no records"
    assert not [r.name for r in records if r.resolve() not in linked], "records the index does not list"
    for r in records:
        headings = [m.group(2) for m in map(_HEADING.match, r.read_text(encoding="utf-8").splitlines()) if m]
        assert headings[1:5] == ["Context", "Decision", "Consequences", "The figure that decided it"], (r.name, headings)


def test_the_flags_table_has_its_markers_in_the_configuration_doc() -> None:
    """The generated flags table lives in docs/configuration.md (tests/test_settings.py checks its content)."""
    text = (ROOT / "docs" / "configuration.md").read_text(encoding="utf-8")
    begin, end = text.find("<!-- flags:begin -->"), text.find("<!-- flags:end -->")
    assert 0 <= begin < end, "docs/configuration.md needs its flags table between the flags markers"
    assert "| flag | variable | default | meaning |" in text[begin:end]
    assert "<!-- flags:begin -->" not in (ROOT / "README.md").read_text(encoding="utf-8"), "one flags table, not two"


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: d.relative_to(ROOT).as_posix())
def test_relative_links_resolve(doc: Path) -> None:
    problems = broken_links(doc)
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: d.relative_to(ROOT).as_posix())
def test_no_path_outside_the_repository(doc: Path) -> None:
    problems = outside_paths(doc)
    assert not problems, "\n".join(problems)


# --- the checker itself, on made-up documents: each rule catches what it is for ---------------

def test_the_link_check_catches_a_missing_file_and_a_missing_heading() -> None:
    doc = ROOT / "docs" / "example.md"
    text = ("# Title\n\nSee [the API](../README.md#api), [a gap](missing.md), [a bad anchor](../README.md#nope),\n"
            "[up and out](../../elsewhere.md), [the web](https://example.org/x.md), [here](#title).\n\n"
            "    [code, not a link](nowhere.md)\n\nand `[inline code](nowhere.md)`.\n")
    problems = broken_links(doc, text)
    assert len(problems) == 3, problems
    assert "no such file docs/missing.md" in problems[0]
    assert "has no heading #nope" in problems[1]
    assert "points outside the repository" in problems[2]


def test_the_path_check_catches_machine_paths_but_not_urls_or_image_paths() -> None:
    doc = ROOT / "docs" / "example.md"
    text = ("data at ../shared/data/lego, or /work/main/runs, or ~/nerf, or /tmp/x.log\n"
            "fine: ../reports/lego.md, http://127.0.0.1:8000/docs, https://github.com/bmild/nerf,\n"
            "--tmpfs /tmp, -v $PWD/s:/opt/nerfgrad/scenes:ro, 0.0075..0.375\n")
    problems = outside_paths(doc, text, allowed="COPY scenes/ /opt/nerfgrad/scenes/")
    assert [p.split(": ", 1)[1].split()[0] for p in problems] == ["'../shared/data/lego'", "'/work/main/runs'",
                                                                 "'/tmp/x.log'", "'~/nerf'"], problems


def test_a_heading_with_inline_code_keeps_it_in_its_anchor() -> None:
    assert "a-viewer-nerfgrad-view" in anchors("# Title\n\n## A viewer: `nerfgrad-view`\n\n    # not a heading\n")
    assert "not-a-heading" not in anchors("```\n# not a heading\n```\n")


def test_slugs_follow_github() -> None:
    assert slug("Where a single caller's time goes") == "where-a-single-callers-time-goes"
    assert slug("The gRPC `Plan` stream") == "the-grpc-plan-stream"
    assert slug("Start-up and graceful shutdown") == "start-up-and-graceful-shutdown"
