"""The requirements the Docker image installs, one per line: the project's dependencies and its
``pipeline`` extra, read from pyproject.toml so that the list lives in one place.

The image ships the pipeline (``docker run IMAGE build NAME --data /data``), so every command
``nerfgrad --help`` lists runs in it; tests/test_image.py checks that against this list.

    python deploy/image_requirements.py [PYPROJECT] > requirements.txt
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

#: The extras of pyproject.toml the image installs beside the dependencies.
IMAGE_EXTRAS = ("pipeline",)


def requirements(pyproject: Path) -> list[str]:
    project = tomllib.loads(pyproject.read_text())["project"]
    extras = project.get("optional-dependencies", {})
    missing = [e for e in IMAGE_EXTRAS if e not in extras]
    if missing:
        raise SystemExit(f"{pyproject}: no optional-dependencies {missing} (the image installs them)")
    return list(project["dependencies"]) + [r for e in IMAGE_EXTRAS for r in extras[e]]


if __name__ == "__main__":
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[1] / "pyproject.toml"
    print("\n".join(requirements(path)))
