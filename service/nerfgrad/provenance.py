"""Where a written figure or artefact came from: the commit that made it and the hashes of its
inputs.

Both the pipeline (scene.json's ``provenance``) and the evaluation (every report's stamp line)
write these, so they live below both: neither layer imports the other for a stamp.
"""

from __future__ import annotations

import hashlib
import subprocess
from pathlib import Path


def sha256(path: Path) -> str:
    """The file's SHA-256, read in 1 MiB blocks (NeRF weights run to tens of MB)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def git_commit() -> str | None:
    """HEAD of the checkout this package runs from, or None outside one (an installed package,
    the Docker image): a stamp says "unknown" rather than naming another checkout's commit."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None
