"""What a short sleep costs the next engine call, in one process: why the server spins.

    .venv/bin/python -m bench.wakeup                 # scenes/lego
    .venv/bin/python -m bench.wakeup --calls 3000 --json reports/bench/wakeup.json

Times one single-point gradient (the scene's default method, 1 torch thread) after each of:

- nothing (back to back: the hot-loop figure bench.engine reports);
- a 0.1 ms ``time.sleep`` (what an event loop waiting for the next request does);
- the same sleep, then 1 ms of busy-waiting (if the cost were the core's wake-up or clock ramp,
  this would bring the speed back);
- 1.5 ms of busy-waiting instead of any sleep (what ``nerfgrad serve --spin-us`` does);
- one zero-work FastAPI request handled in the same thread (bench.rest's floor app: the
  request code that runs between two engine calls in the server).

Prints the median per case and its ratio to back to back. Not run in CI; on a busy or different
machine the ratios differ: say which machine ran it.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import platform
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from bench.harness import add_json_option, percentiles_ms, time_calls, write_json
from bench.rest import floor_app
from nerfgrad.engine import Engine
from nerfgrad.scene import default_scenes_dir, load_scene


def _busy(seconds: float) -> None:
    t = time.perf_counter() + seconds
    while time.perf_counter() < t:
        pass


def _fastapi_call() -> Callable[[], None]:
    """One POST to bench.rest's zero-work FastAPI route, driven through ASGI in this thread."""
    app = floor_app("fastapi")
    body = json.dumps({"points": [[0.1, 0.2, 0.3]]}).encode()
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "scheme": "http", "path": "/scenes/lego/gradient", "raw_path": b"/scenes/lego/gradient",
             "query_string": b"", "root_path": "", "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 2),
             "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]}

    async def receive() -> dict:
        return {"type": "http.request", "body": body, "more_body": False}

    async def send(_: dict) -> None:
        pass

    loop = asyncio.new_event_loop()
    return lambda: loop.run_until_complete(app(dict(scope), receive, send))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=Path, default=default_scenes_dir())
    ap.add_argument("--scene", default="lego")
    ap.add_argument("--calls", type=int, default=1500, help="timed engine calls per case")
    add_json_option(ap)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    engine = Engine(load_scene(a.scenes, a.scene))
    engine.warm_up()
    x = np.array([[0.1, 0.2, 0.3]], np.float32)
    cases: dict[str, Callable[[], None]] = {
        "back to back": lambda: None,
        "after a 0.1 ms sleep": lambda: time.sleep(1e-4),
        "after a 0.1 ms sleep and 1 ms busy": lambda: (time.sleep(1e-4), _busy(1e-3)),
        "after 1.5 ms busy (no sleep)": lambda: _busy(1.5e-3),
        "after one FastAPI request": _fastapi_call(),
    }
    med = {}
    for name, before in cases.items():
        ts = time_calls(lambda: engine.gradient(x), min_calls=a.calls, warmup=0, before=before)
        med[name] = percentiles_ms(ts, (50,))["p50_ms"]
    env = f"{platform.machine()}, 1 torch thread, scene '{a.scene}', one-point gradient, {a.calls} calls per case"
    print(f"{env}\n")
    print("| before each call | engine ms (median) | x back to back |")
    print("|---|---:|---:|")
    for name, ms in med.items():
        print(f"| {name} | {ms:.3f} | {ms / med['back to back']:.2f} |")
    if a.json:
        write_json(a.json, {"environment": env, "median_ms": med,
                            "ratio": {k: v / med["back to back"] for k, v in med.items()}}, "bench.wakeup", argv)
    return 0


if __name__ == "__main__":
    sys.exit(main())
