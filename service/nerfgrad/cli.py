"""The ``nerfgrad`` command: a registry of subcommands, each a ``main_x(argv)`` function.

Adding a command is one line in :data:`COMMANDS`: the words that name it, the ``module:function``
that implements it (imported only when that command runs, so ``nerfgrad --help`` stays fast and
a command's heavy imports never burden another), and a one-line description. The function
receives the remaining arguments, parses them itself (argparse, ``prog="nerfgrad <words>"``) and
returns None or an exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from pathlib import Path
from typing import Callable

from nerfgrad import __version__

#: words -> ("module:function", description). Multi-word commands ("nerf train") are fine.
COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("nerfgrad.cli:main_serve", "serve the scenes over REST (and gRPC) with dynamic batching"),
    "nerf train": ("nerfgrad.build.nerf.train:main_train", "train a NeRF on NeRF-synthetic images (resumable)"),
    "nerf eval": ("nerfgrad.build.nerf.evaluate:main_eval", "PSNR of a scene's NeRF on the test views, with a picture"),
    "nerf import": ("nerfgrad.build.nerf.evaluate:main_import", "convert a nerf-pytorch .tar checkpoint to safetensors"),
    "demo-scene": ("nerfgrad.build.demo:main_demo_scene", "write a small synthetic scene to try the server with"),
    "bake": ("nerfgrad.build.pipeline:main_bake", "turn a NeRF into a served scene: bake, heads, evaluation, report"),
    "report": ("nerfgrad.build.pipeline:main_report", "regenerate reports/<scene>.md from the bake's work dir"),
    "eval-planning": ("nerfgrad.evaluation.planning:main_eval_planning",
                      "reactive planning on a scene: seeded pairs, ground-truth collisions, pictures in reports/"),
}


def _usage() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = [f"usage: nerfgrad <command> [args]   (nerfgrad {__version__})", "", "commands:"]
    lines += [f"  {c:<{width}}  {d}" for c, (_, d) in sorted(COMMANDS.items())]
    lines += ["", "Run 'nerfgrad <command> --help' for a command's options."]
    return "\n".join(lines)


def _resolve(target: str) -> Callable[[list[str]], int | None]:
    module, _, func = target.partition(":")
    return getattr(importlib.import_module(module), func)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] == "--version":
        print(__version__)
        return 0
    for words in sorted(COMMANDS, key=lambda c: -len(c.split())):  # longest match first
        n = len(words.split())
        if args[:n] == words.split():
            return int(_resolve(COMMANDS[words][0])(args[n:]) or 0)
    print(f"nerfgrad: unknown command {' '.join(args[:2])!r}\n\n{_usage()}", file=sys.stderr)
    return 2


# --- serve -------------------------------------------------------------------------------------

def _env(name: str, default, cast=str):
    """Flags default to NERFGRAD_<NAME> when set (containers configure by environment)."""
    v = os.environ.get(f"NERFGRAD_{name}")
    return default if v in (None, "") else cast(v)


def main_serve(argv: list[str] | None = None) -> int:
    """`nerfgrad serve`: load every scene under --scenes and serve it until SIGINT/SIGTERM."""
    from nerfgrad.batching import BatchConfig
    from nerfgrad.scene import default_scenes_dir
    from nerfgrad.validation import Limits

    b, lim = BatchConfig(), Limits()
    ap = argparse.ArgumentParser(prog="nerfgrad serve", description=main_serve.__doc__,
                                 epilog="Every flag defaults to the environment variable NERFGRAD_<FLAG> when set "
                                        "(e.g. NERFGRAD_HTTP_PORT); NERFGRAD_SCENES sets --scenes.")
    ap.add_argument("--scenes", type=Path, default=None, help="scenes directory (default: $NERFGRAD_SCENES, "
                                                              "else the repository's scenes/, else ./scenes)")
    ap.add_argument("--host", default=_env("HOST", "127.0.0.1"))
    ap.add_argument("--http-port", type=int, default=_env("HTTP_PORT", 8000, int))
    ap.add_argument("--grpc-port", type=int, default=_env("GRPC_PORT", 50051, int),
                    help="gRPC port (served once the gRPC API is installed)")
    ap.add_argument("--threads", type=int, default=_env("THREADS", b.threads, int),
                    help=f"torch threads per scene worker (default {b.threads})")
    ap.add_argument("--max-batch-points", type=int, default=_env("MAX_BATCH_POINTS", b.max_batch_points, int))
    ap.add_argument("--max-wait-us", type=int, default=_env("MAX_WAIT_US", b.max_wait_us, int),
                    help="how long a batch waits for more requests after its first (microseconds)")
    ap.add_argument("--queue-size", type=int, default=_env("QUEUE_SIZE", b.queue_size, int),
                    help="requests admitted per scene before 503")
    ap.add_argument("--inline-max-points", type=int, default=_env("INLINE_MAX_POINTS", b.inline_max_points, int),
                    help="engine calls of at most this many points run on the event loop, not the worker thread "
                         f"(0: never; default {b.inline_max_points})")
    ap.add_argument("--spin-us", type=int, default=_env("SPIN_US", b.spin_us, int),
                    help="after each answer the event loop polls without sleeping for this long, so a caller "
                         "that comes straight back is answered sooner, at the cost of a busy core meanwhile "
                         f"(0: sleep at once; default {b.spin_us})")
    ap.add_argument("--no-batching", action="store_true", default=_env("NO_BATCHING", False, lambda v: v == "1"),
                    help="one request per engine call (for comparisons)")
    ap.add_argument("--max-points", type=int, default=_env("MAX_POINTS", lim.max_points, int),
                    help="most points in one request (413 beyond)")
    ap.add_argument("--max-body-bytes", type=int, default=_env("MAX_BODY_BYTES", lim.max_body_bytes, int))
    ap.add_argument("--access-log", action="store_true", default=_env("ACCESS_LOG", False, lambda v: v == "1"))
    ap.add_argument("--log-level", default=_env("LOG_LEVEL", "info"))
    a = ap.parse_args(argv)

    from nerfgrad.server import ServeConfig, serve

    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:  # a bad value is a usage error (flag or NERFGRAD_* variable), not a traceback
        batch = BatchConfig(max_batch_points=a.max_batch_points, max_wait_us=a.max_wait_us, queue_size=a.queue_size,
                            threads=a.threads, inline_max_points=a.inline_max_points, spin_us=a.spin_us)
        limits = Limits(a.max_points, a.max_body_bytes)
    except ValueError as e:
        ap.error(f"{e} (flag --{str(e).split()[0].replace('_', '-')} or its NERFGRAD_ variable)")
    if a.no_batching:
        batch = batch.unbatched()
    serve(ServeConfig(scenes_dir=a.scenes or default_scenes_dir(), host=a.host, http_port=a.http_port,
                      grpc_port=a.grpc_port, batch=batch, limits=limits,
                      access_log=a.access_log, log_level=a.log_level))
    return 0


if __name__ == "__main__":
    sys.exit(main())
