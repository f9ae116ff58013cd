"""What the pipeline and evaluation commands share of their flags: the one way they parse them, and
the settings several of them declare alike.

Why one parser maker: each command's flags are a config dataclass (:mod:`nerfgrad.settings`), and
every command builds its parser the same way from it, so ``--help``, the exit status of a bad value
(2, one line naming the flag) and the variables read are the same for all of them.

The pipeline and evaluation commands read no ``NERFGRAD_*`` variable for their flags (the table's
``env_prefix`` is None): they are run by hand or by a script that names its flags, not configured
by a container's environment as ``nerfgrad serve`` is. The two exceptions are the variables these
commands have always read: ``$NERFGRAD_DATA`` (``--data``, declared with ``env=``) and
``$NERFGRAD_SCENES`` (the scenes dir when ``--scenes`` is not given, read by
:func:`nerfgrad.scene.default_scenes_dir`).
"""

from __future__ import annotations

import argparse
from typing import Any, Sequence

from nerfgrad.pipeline import REPORTS_DIR as REPORTS  # noqa: F401 - runs/reports, where a regenerated report goes
from nerfgrad.settings import Table, setting


def parse(root: type, argv: Sequence[str] | None, *, prog: str, description: str | None,
          epilog: str | None = None) -> tuple[Any, argparse.ArgumentParser]:
    """``root``'s flags parsed from ``argv`` (None: sys.argv); the config and the parser (for a
    command's own ``parser.error``, which exits 2 with one line). A bad value exits 2 here."""
    table = Table.of(root, env_prefix=None)
    ap = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog)
    table.add_to(ap)
    cfg, _ = table.parse_args(ap, None if argv is None else list(argv))
    return cfg, ap


def scene_name(example: str) -> Any:
    """The positional scene name of a command that reads a served scene."""
    return setting(positional=True, metavar="scene", help=f"served scene name, e.g. {example}")


def scenes_dir() -> Any:
    """``--scenes DIR``: where the served scenes are (unset: $NERFGRAD_SCENES, else scenes/)."""
    return setting(None, metavar="DIR", none="", default_text="$NERFGRAD_SCENES, else the repository's scenes/",
                   help="scenes directory")


def optional_dir(default_text: str, help: str, metavar: str = "DIR") -> Any:
    """An optional directory or file flag whose default is computed by the command (``default_text``);
    an empty value means the default, as it always has."""
    return setting(None, metavar=metavar, none="", default_text=default_text, help=help)
