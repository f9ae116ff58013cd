"""The ``nerfgrad`` command: a registry of subcommands, each a ``main_x(argv)`` function.

Adding a command is one line in :data:`COMMANDS`: the words that name it, the ``module:function``
that implements it (imported only when that command runs, so ``nerfgrad --help`` stays fast and
a command's heavy imports never burden another), and a one-line description. The function
receives the remaining arguments, parses them itself (argparse, ``prog="nerfgrad <words>"``) and
returns None or an exit code.
"""

from __future__ import annotations

import argparse
import logging
import sys

from nerfgrad import __version__
from nerfgrad.settings import resolve as _resolve  # stdlib only: `nerfgrad --help` stays fast

#: words -> ("module:function", description). Multi-word commands ("nerf train") are fine.
COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("nerfgrad.cli:main_serve", "serve the scenes over REST (and gRPC) with dynamic batching"),
    "nerf train": ("nerfgrad.commands.nerf:main_train", "train a NeRF on NeRF-synthetic images (resumable)"),
    "nerf eval": ("nerfgrad.commands.nerf:main_eval", "PSNR of a scene's NeRF on the test views, with a picture"),
    "nerf import": ("nerfgrad.commands.nerf:main_import", "convert a nerf-pytorch .tar checkpoint to safetensors"),
    "demo-scene": ("nerfgrad.commands.demo:main_demo_scene", "write a small synthetic scene to try the server with"),
    "build": ("nerfgrad.commands.build:main_build", "images to a served scene in one command: NeRF, bake, head, report"),
    "bake": ("nerfgrad.commands.bake:main_bake", "turn a NeRF into a served scene: bake, heads, evaluation, report"),
    "report": ("nerfgrad.commands.bake:main_report", "regenerate <scene>.md from the bake's work dir (runs/reports/)"),
    "eval-geometry": ("nerfgrad.commands.evaluate:main_eval_geometry",
                      "a served scene against its exact geometry: distance error, false-free rate, gradient"),
    "table": ("nerfgrad.commands.table:main_table",
              "a scene's distance table: the accelerated path of method 'table' and the box query"),
    "eval-capture": ("nerfgrad.commands.capture:main_eval_capture",
                     "a served scene against its own capture: sparse points and sight lines (no mesh needed)"),
    "eval-lipschitz": ("nerfgrad.commands.evaluate:main_eval_lipschitz",
                       "how steep a served distance can be: the bound a client-side cache relies on"),
    "eval-planning": ("nerfgrad.commands.evaluate:main_eval_planning",
                      "reactive planning on a scene: seeded pairs, ground-truth collisions, pictures in runs/reports/"),
}


def _usage() -> str:
    width = max(len(c) for c in COMMANDS)
    lines = [f"usage: nerfgrad <command> [args]   (nerfgrad {__version__})", "", "commands:"]
    lines += [f"  {c:<{width}}  {d}" for c, (_, d) in sorted(COMMANDS.items())]
    lines += ["", "Run 'nerfgrad <command> --help' for a command's options."]
    return "\n".join(lines)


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

def main_serve(argv: list[str] | None = None) -> int:
    """`nerfgrad serve`: load every scene under --scenes and serve it over REST and gRPC until
    SIGINT or SIGTERM."""
    from nerfgrad.scene import SceneError
    from nerfgrad.server import ServeConfig, serve
    from nerfgrad.settings import ENV_PREFIX, Table

    table = Table.of(ServeConfig)
    ap = argparse.ArgumentParser(
        prog="nerfgrad serve", description=main_serve.__doc__,
        epilog=f"Every flag --x-y also reads the environment variable {ENV_PREFIX}X_Y when the flag is not given "
               f"(a container configures the server that way: {ENV_PREFIX}HTTP_PORT=8000); a flag beats its "
               f"variable. Booleans take 1/0, true/false, yes/no, on/off; --no-x reads {ENV_PREFIX}NO_X. "
               "A bad value stops the server before anything loads, and a scene that cannot be served stops it "
               "with one line naming the file and the field: both with exit status 2.")
    table.add_to(ap)
    cfg, _ = table.parse_args(ap, argv)
    logging.basicConfig(level=cfg.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        serve(cfg)
    except SceneError as e:  # a damaged scene: the loader's message names the file and field; no traceback
        print(f"nerfgrad serve: {' '.join(str(e).splitlines())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
