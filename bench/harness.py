"""The benchmarks' one harness: timing loops, percentiles, the stamp every result carries, JSON out,
and the scene a benchmark runs on.

Why one: a figure is only comparable with another when both were timed by the same loop,
summarised by the same percentile and stamped with the commit and machine that made them. Every
script in bench/ uses these instead of its own.

Conventions: times are seconds in, milliseconds in the summaries (``*_ms``); percentiles are
numpy's (linear interpolation between order statistics); a "best" time is the minimum over the
calls, because on a shared machine other jobs only ever add time.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Awaitable, Callable, Iterator, Sequence

import numpy as np

from nerfgrad.scene import default_scenes_dir, list_scenes

#: The repository root (bench/..): where reports/ and runs/ are.
ROOT = Path(__file__).resolve().parents[1]


# --- timing loops -----------------------------------------------------------------------------

def time_calls(fn: Callable[[], object], *, min_calls: int = 1, seconds: float = 0.0, max_calls: int | None = None,
               warmup: int = 1, before: Callable[[], object] | None = None) -> np.ndarray:
    """Seconds per call of ``fn()``, after ``warmup`` untimed calls: at least ``min_calls`` calls,
    and more until ``seconds`` of wall time have passed since the first timed one (at most
    ``max_calls`` in all, when given). ``before()`` runs, untimed, ahead of every timed call."""
    for _ in range(warmup):
        fn()
    ts: list[float] = []
    t_end = time.perf_counter() + seconds
    while len(ts) < min_calls or (time.perf_counter() < t_end and (max_calls is None or len(ts) < max_calls)):
        if before is not None:
            before()
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return np.asarray(ts)


async def atime_calls(call: Callable[[], Awaitable[Any]], calls: int, *, warmup: int = 0,
                      check: Callable[[Any], object] | None = None,
                      each: Callable[[], object] | None = None) -> np.ndarray:
    """Seconds per awaited ``call()``, ``calls`` times in sequence after ``warmup`` untimed ones;
    ``check(result)`` sees every timed result (to assert on it), ``each()`` runs after each (a
    progress bar's update)."""
    for _ in range(warmup):
        await call()
    ts = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        r = await call()
        ts[i] = time.perf_counter() - t0
        if check is not None:
            check(r)
        if each is not None:
            each()
    return ts


async def closed_loop(call: Callable[[int], Awaitable[Any]], clients: int, seconds: float, warmup: float = 0.0,
                      ok: Callable[[Any], bool] | None = None) -> dict:
    """``clients`` tasks, task i awaiting ``call(i)`` back to back: one untimed call each, then
    ``warmup`` seconds not measured (the first second after a server starts was sometimes 20%
    slower here), then ``seconds`` measured. Requests/s over the measured wall time, round-trip
    percentiles, and how many answers ``ok`` refused."""
    lat: list[float] = []
    errors = 0
    t_start = time.perf_counter() + warmup
    t_end = t_start + seconds

    async def worker(i: int) -> None:
        nonlocal errors
        await call(i)  # warm the connection or channel
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            r = await call(i)
            if t0 >= t_start:
                lat.append(time.perf_counter() - t0)
                errors += ok is not None and not ok(r)

    await asyncio.gather(*(worker(i) for i in range(clients)))
    wall = max(time.perf_counter() - t_start, 1e-9)
    return {"clients": clients, "requests": len(lat), "errors": errors, "rps": len(lat) / wall, **percentiles_ms(lat)}


async def paced(call: Callable[[], Awaitable[Any]], hz: float, seconds: float, warmup: float = 1.0) -> dict:
    """One caller at ``hz`` (a control loop: await the answer, then sleep until the next tick),
    ``warmup`` seconds unmeasured, then ``seconds`` measured: round-trip percentiles."""
    lat: list[float] = []
    t_start = time.perf_counter() + warmup
    t_next = time.perf_counter()
    while t_next < t_start + seconds:
        t0 = time.perf_counter()
        await call()
        if t0 >= t_start:
            lat.append(time.perf_counter() - t0)
        t_next += 1.0 / hz
        await asyncio.sleep(max(0.0, t_next - time.perf_counter()))
    return {"hz": hz, "requests": len(lat), **percentiles_ms(lat)}


def percentiles_ms(seconds: Sequence[float] | np.ndarray, qs: Sequence[float] = (50, 99)) -> dict[str, float]:
    """``{"p50_ms": ..., "p99_ms": ...}`` of times given in seconds (NaN for no times)."""
    a = np.asarray(seconds, dtype=np.float64)
    return {f"p{q:g}_ms": 1e3 * float(np.percentile(a, q)) if a.size else float("nan") for q in qs}


# --- the stamp --------------------------------------------------------------------------------

def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def git_commit() -> str | None:
    """HEAD's commit, or None outside a git checkout."""
    return _git("rev-parse", "HEAD")


def machine() -> dict[str, Any]:
    """Host, CPU model, cores, whether the CPU has AVX-512 (None where /proc/cpuinfo cannot say),
    Python, torch version and the torch threads in use now.

    AVX-512 is in it because it decides which engine path serves few-point batches: the compiled
    kernel's self-check refuses it on a CPU whose MKL sums another way (nerfgrad.compiled), and
    the figures of the two paths differ several-fold."""
    import torch

    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        lines = []
    fields: dict[str, str] = {}  # the first processor's, which the others repeat
    for line in lines:
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    cpu = fields.get("model name") or platform.processor() or platform.machine()
    avx512 = any(f.startswith("avx512") for f in fields["flags"].split()) if "flags" in fields else None
    return {"host": platform.node(), "cpu": cpu, "arch": platform.machine(), "cores": os.cpu_count(),
            "avx512": avx512, "python": platform.python_version(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads()}


def machine_line() -> str:
    """The machine in one line, for a report's header."""
    m = machine()
    avx = {True: ", AVX-512", False: ", no AVX-512", None: ""}[m["avx512"]]
    return f"{m['host']}, {m['cpu']}{avx}, {m['cores']} CPUs, Python {m['python']}, torch {m['torch']}"


def load_snapshot() -> dict:
    """Load average and the other processes using CPU right now: timings on a shared machine need them."""
    busy = []
    try:
        ps = subprocess.run(["ps", "-eo", "pid=,pcpu=,args=", "--sort=-pcpu"], capture_output=True, text=True,
                            timeout=5).stdout.splitlines()
        for line in ps[:12]:
            pid, cpu, cmd = line.split(None, 2)
            if int(pid) != os.getpid() and float(cpu) >= 10:
                busy.append(f"{' '.join(cmd.split()[:6])[:90]} ({float(cpu):.0f}% CPU)")
    except (OSError, ValueError, subprocess.SubprocessError):
        pass
    return {"loadavg_1m": round(os.getloadavg()[0], 2), "busy": busy[:4]}


def command(module: str, argv: Sequence[str] | None = None) -> str:
    """The command line that reruns this benchmark, from the repository root."""
    args = list(sys.argv[1:] if argv is None else argv)
    return f".venv/bin/python -m {module}" + (" " + shlex.join(args) if args else "")


def stamp(module: str, argv: Sequence[str] | None = None) -> dict[str, Any]:
    """What every result carries: the command, the commit (and whether the tree had uncommitted
    changes to tracked files), the machine, its load, and the date (UTC)."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {"command": command(module, argv), "commit": git_commit(), "dirty": None if status is None else bool(status),
            "machine": machine(), "load": load_snapshot(),
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


# --- JSON out ---------------------------------------------------------------------------------

def add_json_option(ap: argparse.ArgumentParser) -> None:
    """``--json PATH`` (also spelt ``--out``, its older name): write the results there, stamped."""
    ap.add_argument("--json", "--out", dest="json", type=Path, default=None, metavar="PATH",
                    help="also write the results as JSON here, stamped with the command, commit and machine")


def write_json(path: Path, payload: dict, module: str | None = None, argv: Sequence[str] | None = None) -> Path:
    """``payload`` as indented JSON at ``path`` (folders made). With ``module``, a fresh
    :func:`stamp` is added as ``"stamp"`` unless the payload already carries one (a report
    rewritten from an earlier run keeps the stamp of the run that measured it)."""
    if module is not None and "stamp" not in payload:
        payload = {**payload, "stamp": stamp(module, argv)}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n")
    return path


# --- the scene --------------------------------------------------------------------------------

def paper_shape() -> dict[str, Any]:
    """build_demo_scene's arguments for the paper's layer widths, as the Lego scene's: NeRF W=128,
    L=10, head l_ir 16 + l_add (128, 128) (the demo's own defaults are the test fixture's, smaller)."""
    from nerfgrad.model.head import HeadConfig

    return dict(width=128, pos_freqs=10, head=HeadConfig(radius_width=16, add_hidden=(128, 128)))


@contextlib.contextmanager
def bench_scene(scenes: Path | None, scene: str | None, demo: bool, **demo_build: Any) -> Iterator[tuple[Path, str]]:
    """(scenes dir, scene name) to benchmark: ``scenes``/``scene`` (defaults: the server's scenes
    dir and its first scene); or, with ``demo`` or when there is no scene at all, the synthetic
    demo scene built into a temporary dir for the duration (``demo_build``: build_demo_scene's
    keyword arguments, e.g. :func:`paper_shape`)."""
    if demo or (scenes is None and not list_scenes(default_scenes_dir())):
        from nerfgrad.pipeline.demo import build_demo_scene

        with tempfile.TemporaryDirectory(prefix="nerfgrad-bench-") as tmp:
            build_demo_scene(tmp, "demo", **demo_build)
            yield Path(tmp), "demo"
        return
    scenes = scenes or default_scenes_dir()
    yield scenes, scene or list_scenes(scenes)[0]


def add_scene_options(ap: argparse.ArgumentParser) -> None:
    """--scenes, --scene and --demo, as :func:`bench_scene` reads them."""
    ap.add_argument("--scenes", type=Path, default=None, help="scenes dir (default: the server's)")
    ap.add_argument("--scene", default=None, help="scene name (default: the dir's first)")
    ap.add_argument("--demo", action="store_true", help="benchmark a freshly built synthetic demo scene instead")


def add_bake_options(ap: argparse.ArgumentParser) -> None:
    """--scenes, --scene and --work, for the benchmarks that read a finished `nerfgrad bake`
    (bench.peers, bench.head_size); :func:`bake_work_dir` resolves --work."""
    ap.add_argument("--scenes", type=Path, default=ROOT / "scenes")
    ap.add_argument("--scene", default="lego")
    ap.add_argument("--work", type=Path, default=None, help="the bake's work dir (default runs/bake-<scene>)")


def bake_work_dir(args: argparse.Namespace) -> Path:
    return args.work or ROOT / "runs" / f"bake-{args.scene}"
