"""Where a single caller's time goes inside the server: py-spy samples of `nerfgrad serve` while one
client sends single-point REST gradients back to back, or one gRPC Plan stream steps in lock step.

    .venv/bin/pip install py-spy                  # a sampling profiler; not a project dependency
    .venv/bin/python -m bench.hotspots rest        # or: plan, plan --guide none
    .venv/bin/python -m bench.hotspots rest --seconds 10 --top 40 --json reports/bench/hotspots-rest.json

Prints, for the functions that hold most of the server's samples, the share of samples whose stack
contains them (inclusive), and the per-request (per-step) wall time the samples imply. Why: the
benchmarks say how long a call takes end to end; this says which part of the server is the cost
(the engine, the policy, the HTTP stack), which is what decides what to make faster. The server is
the real one (`python -m nerfgrad serve`, 1 torch thread, tools.testing.serve_process); only
the sampling is added (py-spy reads the process from outside, --nonblocking). Not run in CI.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench import http1
from bench.grpc_api import streams
from bench.harness import add_json_option, write_json
from nerfgrad.scene import default_scenes_dir
from tools.testing import serve_process

RATE_HZ = 500


def inclusive(raw: Path, calls: int, top: int) -> list[dict]:
    """py-spy's raw (collapsed-stack) output -> the ``top`` functions by inclusive share of the
    samples, each with the per-call milliseconds the samples imply."""
    total, incl = 0, collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not stack:
            continue
        total += int(n)
        for f in {re.sub(r":\d+\)", ")", fr) for fr in stack.split(";")}:
            incl[f] += int(n)
    # each sample stands for 1 / RATE_HZ seconds of one thread's time
    return [{"function": f, "share": c / total, "ms_per_call": c * 1e3 / RATE_HZ / max(calls, 1)}
            for f, c in incl.most_common(top)] if total else []


def summarise(rows: list[dict]) -> list[str]:
    """Lines "share  ms/call  function (file)"."""
    return ([f"{100 * r['share']:5.1f}%  {r['ms_per_call']:7.3f} ms/call  {r['function']}" for r in rows]
            or ["no samples"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("rest", "plan"))
    ap.add_argument("--scenes", type=Path, default=default_scenes_dir())
    ap.add_argument("--scene", default="lego")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--guide", choices=("grid", "none"), default=None, help="plan: the stream's guide")
    ap.add_argument("--top", type=int, default=30)
    add_json_option(ap)
    a = ap.parse_args(argv)
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    if not Path(spy).exists():
        raise SystemExit("py-spy is not installed: .venv/bin/pip install py-spy")
    raw = Path(tempfile.mkdtemp()) / "spy.txt"

    def record(pid: int) -> subprocess.Popen:
        return subprocess.Popen([spy, "record", "-p", str(pid), "-d", str(int(a.seconds)), "-r", str(RATE_HZ),
                                 "-f", "raw", "-o", str(raw), "--nonblocking"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    if a.what == "rest":
        body = json.dumps({"points": [[0.3, 0.2, 0.5]]}).encode()
        req = http1.request("POST", f"/scenes/{a.scene}/gradient", body, {"Content-Type": "application/json"})
        with serve_process(a.scenes, ["--threads", "1"]) as srv:
            asyncio.run(http1.load(srv.port, req, 1, 2.0))  # warm up
            p = record(srv.proc.pid)
            time.sleep(0.5)
            r = asyncio.run(http1.load(srv.port, req, 1, a.seconds - 1.0, warmup=0.0))  # warmed up above
            p.wait()
        calls, what = r["requests"], f"single-point REST gradients: p50 {r['p50_ms']:.2f} ms"
    else:
        from tqdm import tqdm

        from nerfgrad_client import AsyncGrpcClient

        with serve_process(a.scenes, ["--threads", "1"]) as srv:
            async def go() -> dict:
                async with AsyncGrpcClient(srv.grpc_target, timeout=120) as c:
                    bar = tqdm(disable=True)
                    await streams(c, a.scene, 1, 500, bar, a.guide)  # warm up
                    p = record(srv.proc.pid)
                    await asyncio.sleep(0.5)
                    t_end, steps, out = time.perf_counter() + a.seconds - 1.0, 0, {}
                    while time.perf_counter() < t_end:
                        out = await streams(c, a.scene, 1, 300, bar, a.guide)
                        steps += 300
                    await asyncio.to_thread(p.wait)
                    return {**out, "steps": steps}
            r = asyncio.run(go())
        calls, what = r["steps"], f"one Plan stream (guide {a.guide or 'grid'}): p50 {r['p50_ms']:.2f} ms per step"
    rows = inclusive(raw, calls, a.top)
    print(f"[profile] {what}; {calls} calls sampled at {RATE_HZ} Hz for {a.seconds - 1.0:.0f} s")
    print("\n".join(summarise(rows)))
    if a.json:
        write_json(a.json, {"what": what, "calls": calls, "rate_hz": RATE_HZ, "functions": rows},
                   "bench.hotspots", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
