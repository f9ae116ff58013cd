"""``nerfgrad-view``: see the geometry a nerfgrad server serves, in the browser (viser).

    pip install 'nerfgrad-client[viewer]'
    nerfgrad-view --target http://HOST:8000 [--grpc HOST:50051]     # then open http://127.0.0.1:8080

Per scene: the obstacle surface (marching cubes of the served occupancy at the smallest trained
radius), a slice you drag and turn coloured by the served distance with gradient arrows (they
point away from obstacles), start and goal handles that plan on release (the server's /plan, drawn
by clearance), and live robots on gRPC Plan streams; with ``--capture``, a capture's evidence (eval-capture's
cameras, sparse points, and where the map claims too much). It uses the public API only (Client and
GrpcClient), so it works against any running server. World units throughout.

:mod:`.geometry` holds the pure functions (grids, marching cubes, colour maps), :mod:`.app` the
viser app. Needs the ``viewer`` extra (viser, scikit-image); the rest of the client does not.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from ..http_client import DEFAULT_URL

__all__ = ["main", "parse_args"]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="nerfgrad-view", description=__doc__.splitlines()[0])
    ap.add_argument("--target", default=DEFAULT_URL, help="the server's REST base URL (default %(default)s)")
    ap.add_argument("--grpc", default=None, help="the server's gRPC host:port (default: the target's host, port 50051)")
    ap.add_argument("--host", default="127.0.0.1", help="where to serve the viewer page (default %(default)s)")
    ap.add_argument("--port", type=int, default=8080, help="the viewer page's port (default %(default)s)")
    ap.add_argument("--surface-resolution", type=int, default=64, help="grid points per axis for the surface")
    ap.add_argument("--slice-resolution", type=int, default=96, help="points per side of the distance slice")
    ap.add_argument("--cache-dir", type=Path, default=None,
                    help="also keep surfaces in this folder between runs, per scene version "
                         "(default: in memory only, for this run)")
    ap.add_argument("--poll-s", type=float, default=1.0, help="health poll period, seconds")
    ap.add_argument("--capture", type=Path, default=None,
                    help="eval-capture's capture-NAME.npz (runs/reports/): draw the capture's cameras, sparse points "
                         "and the points where the map claims too much over scene NAME")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.WARNING)
    try:
        from .app import Viewer, ViewerOptions
    except ImportError as e:  # viser or scikit-image missing
        print(f"nerfgrad-view needs the viewer extra: pip install 'nerfgrad-client[viewer]' ({e})", file=sys.stderr)
        return 2
    viewer = Viewer(ViewerOptions(target=a.target, grpc=a.grpc, host=a.host, port=a.port,
                                  surface_resolution=a.surface_resolution, slice_resolution=a.slice_resolution,
                                  cache_dir=a.cache_dir, poll_s=a.poll_s, capture=a.capture)).start()
    print(f"nerfgrad-view: {viewer.url} (server {a.target}, gRPC {viewer.grpc_target}); Ctrl-C stops", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
