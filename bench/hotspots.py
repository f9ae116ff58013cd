"""Where a single caller's time goes inside the server: py-spy samples of `nerfgrad serve` while one
client sends single-point REST gradients back to back, or one gRPC Plan stream steps in lock step.

    .venv/bin/pip install py-spy                  # a sampling profiler; not a project dependency
    .venv/bin/python bench/hotspots.py rest        # or: plan, plan --guide none
    .venv/bin/python bench/hotspots.py rest --seconds 10 --top 40

Prints, for the functions that hold most of the server's samples, the share of samples whose stack
contains them (inclusive), and the per-request (per-step) wall time the samples imply. Why: the
benchmarks say how long a call takes end to end; this says which part of the server is the cost
(the engine, the policy, the HTTP stack), which is what decides what to make faster. The server is
the real one (`python -m nerfgrad serve`, 1 torch thread); only the sampling is added (py-spy reads
the process from outside, --nonblocking). Not run in CI.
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

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


RATE_HZ = 500


def summarise(raw: Path, calls: int, top: int) -> list[str]:
    """py-spy's raw (collapsed-stack) output -> lines "share  ms/call  function (file)"."""
    total, incl = 0, collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not stack:
            continue
        total += int(n)
        for f in {re.sub(r":\d+\)", ")", fr) for fr in stack.split(";")}:
            incl[f] += int(n)
    # each sample stands for 1 / RATE_HZ seconds of one thread's time
    return [f"{100 * c / total:5.1f}%  {c * 1e3 / RATE_HZ / max(calls, 1):7.3f} ms/call  {f}"
            for f, c in incl.most_common(top)] if total else ["no samples"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("rest", "plan"))
    ap.add_argument("--scenes", type=Path, default=ROOT / "scenes")
    ap.add_argument("--scene", default="lego")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--guide", choices=("grid", "none"), default=None, help="plan: the stream's guide")
    ap.add_argument("--top", type=int, default=30)
    a = ap.parse_args(argv)
    spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    if not Path(spy).exists():
        raise SystemExit("py-spy is not installed: .venv/bin/pip install py-spy")
    raw = Path(tempfile.mkdtemp()) / "spy.txt"
    import grpc_api  # bench/grpc_api.py and bench/rest.py: this folder is sys.path[0] for a script
    import rest

    def record(pid: int) -> subprocess.Popen:
        return subprocess.Popen([spy, "record", "-p", str(pid), "-d", str(int(a.seconds)), "-r", str(RATE_HZ),
                                 "-f", "raw", "-o", str(raw), "--nonblocking"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    if a.what == "rest":
        body = json.dumps({"points": [[0.3, 0.2, 0.5]]}).encode()
        req = rest._request("POST", f"/scenes/{a.scene}/gradient", body, {"Content-Type": "application/json"})
        with rest.Server(a.scenes, ["--threads", "1"]) as srv:
            asyncio.run(rest._load(srv.port, req, 1, 2.0))  # warm up
            p = record(srv.proc.pid)
            time.sleep(0.5)
            r = asyncio.run(rest._load(srv.port, req, 1, a.seconds - 1.0, warmup=0.0))  # warmed up above
            p.wait()
        calls, what = r["requests"], f"single-point REST gradients: p50 {r['p50_ms']:.2f} ms"
    else:
        from tqdm import tqdm

        from nerfgrad_client import AsyncGrpcClient

        with rest.Server(a.scenes, ["--threads", "1"]) as srv:
            async def go() -> dict:
                async with AsyncGrpcClient(f"127.0.0.1:{srv.grpc}", timeout=120) as c:
                    bar = tqdm(disable=True)
                    await grpc_api.streams(c, a.scene, 1, 500, bar, a.guide)  # warm up
                    p = record(srv.proc.pid)
                    await asyncio.sleep(0.5)
                    t_end, steps, out = time.perf_counter() + a.seconds - 1.0, 0, {}
                    while time.perf_counter() < t_end:
                        out = await grpc_api.streams(c, a.scene, 1, 300, bar, a.guide)
                        steps += 300
                    await asyncio.to_thread(p.wait)
                    return {**out, "steps": steps}
            r = asyncio.run(go())
        calls, what = r["steps"], f"one Plan stream (guide {a.guide or 'grid'}): p50 {r['p50_ms']:.2f} ms per step"
    print(f"[profile] {what}; {calls} calls sampled at {RATE_HZ} Hz for {a.seconds - 1.0:.0f} s")
    print("\n".join(summarise(raw, calls, a.top)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
