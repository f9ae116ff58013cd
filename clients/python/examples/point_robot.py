"""A point robot, simulated at 100 Hz, flying across the Lego scene on accelerations streamed
from a nerfgrad server over one gRPC Plan stream. It prints its clearance as it goes.

    python examples/point_robot.py                      # server on 127.0.0.1:50051, scene lego
    python examples/point_robot.py --target nerfgrad:50051 --realtime

Each control tick the robot sends its state (position, velocity) and gets back the Riemannian
Motion Policy's acceleration (goal attractor + obstacle avoidance, resolved), with the obstacle
distance and gradient the server used; it integrates that acceleration for one tick
(semi-implicit Euler) and sends the new state. The default start and goal lie on either side of
the model, on a straight line through it, so the robot has to go around.

Units: scene (world) units, seconds; the gradient points away from obstacles. Needs only
nerfgrad-client (numpy, grpcio; no torch).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from nerfgrad_client import GrpcClient, NerfgradError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", default="127.0.0.1:50051", help="gRPC host:port of the nerfgrad server")
    ap.add_argument("--scene", default="lego")
    ap.add_argument("--start", type=float, nargs=3, default=[1.4, 0.0, 0.6], metavar=("X", "Y", "Z"))
    ap.add_argument("--goal", type=float, nargs=3, default=[-1.4, 0.0, 0.6], metavar=("X", "Y", "Z"))
    ap.add_argument("--hz", type=float, default=100.0, help="control rate (simulated)")
    ap.add_argument("--max-time", type=float, default=40.0, help="give up after this much simulated time (s)")
    ap.add_argument("--tolerance", type=float, default=0.05, help="'reached' within this distance of the goal")
    ap.add_argument("--print-every", type=float, default=0.5, help="print a line every this many seconds")
    ap.add_argument("--realtime", action="store_true", help="pace the loop to the wall clock, as a robot would")
    ap.add_argument("--wait", type=float, default=60.0, help="how long to wait for the server to come up (s)")
    a = ap.parse_args(argv)

    dt = 1.0 / a.hz
    goal = np.array(a.goal)
    x, v = np.array(a.start, dtype=float), np.zeros(3)
    state = {"x": x, "v": v}

    def states():
        """The robot's states, one per tick; integrates the answer to the previous one."""
        n = int(a.max_time * a.hz)
        next_tick = time.perf_counter()
        for _ in range(n):
            yield state["x"].copy(), state["v"].copy()
            if np.linalg.norm(state["x"] - goal) < a.tolerance and np.linalg.norm(state["v"]) < 0.1:
                return
            if a.realtime:
                next_tick += dt
                time.sleep(max(0.0, next_tick - time.perf_counter()))

    client = GrpcClient(a.target, timeout=None)
    info = _wait_for_scene(client, a.scene, a.wait)
    print(f"scene {info.name!r} ({info.units}); start {a.start} -> goal {a.goal}, {a.hz:g} Hz")
    print(f"{'t [s]':>7} {'x':>7} {'y':>7} {'z':>7} {'clearance':>10} {'speed':>7}")

    min_clear, path, steps, t0 = np.inf, 0.0, 0, time.perf_counter()
    every = max(1, round(a.print_every * a.hz))
    try:
        for step in client.plan_stream(a.scene, states(), goal=goal):
            x, v = state["x"], state["v"]
            min_clear = min(min_clear, step.distance)
            if step.seq % every == 0:
                print(f"{step.seq * dt:7.2f} {x[0]:7.3f} {x[1]:7.3f} {x[2]:7.3f} {step.distance:10.4f} "
                      f"{np.linalg.norm(v):7.3f}")
            v_new = v + step.acceleration * dt          # semi-implicit Euler
            x_new = x + v_new * dt
            path += float(np.linalg.norm(x_new - x))
            state["x"], state["v"] = x_new, v_new
            steps += 1
    except NerfgradError as e:
        print(f"stream failed: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    finally:
        client.close()

    wall = time.perf_counter() - t0
    err = float(np.linalg.norm(state["x"] - goal))
    reached = err < a.tolerance
    print(f"{'reached' if reached else 'did not reach'} the goal after {steps} ticks ({steps * dt:.2f} s simulated, "
          f"{wall:.2f} s wall, {steps / wall:.0f} ticks/s); distance to goal {err:.3f}, path {path:.3f}, "
          f"straight line {np.linalg.norm(goal - np.array(a.start)):.3f}, minimum clearance {min_clear:.4f}")
    return 0 if reached else 2


def _wait_for_scene(client: GrpcClient, scene: str, wait_s: float):
    """The scene's metadata, retrying while the server starts (a container may start first)."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return client.scene(scene, timeout=5)
        except NerfgradError as e:
            if time.monotonic() > deadline or e.status == "NOT_FOUND":
                raise
            time.sleep(1.0)


if __name__ == "__main__":
    sys.exit(main())
