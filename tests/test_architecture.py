"""docs/architecture.md's rule, checked: serving never imports a trainer."""

from __future__ import annotations

import subprocess
import sys

TRAINERS = ("nerfgrad.build.training", "nerfgrad.build.pipeline", "nerfgrad.build.bake",
            "nerfgrad.build.nerf.train")


def test_the_server_imports_no_trainer() -> None:
    code = ("import sys, nerfgrad.server, nerfgrad.api.rest, nerfgrad.api.grpc, nerfgrad.motion.policy; "
            f"print(sorted(m for m in {TRAINERS!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"serving imported trainer modules: {out.stdout.strip()}"
