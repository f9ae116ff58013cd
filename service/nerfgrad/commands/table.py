"""``nerfgrad table``: make a served scene's distance table, the accelerated path that method
"table" and the box query use (:mod:`nerfgrad.table`, :mod:`nerfgrad.pipeline.table`)."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass

from nerfgrad import table as distance_table
from nerfgrad.commands.flags import parse, scene_name, scenes_dir
from nerfgrad.settings import check, setting


@dataclass(kw_only=True)
class TableCommand:
    """``nerfgrad table``'s flags."""

    scene: str = scene_name("lego")
    scenes: str | None = scenes_dir()
    resolution: int = setting(distance_table.DEFAULT_RESOLUTION, min=distance_table.MIN_RESOLUTION,
                              max=distance_table.MAX_RESOLUTION, metavar="N",
                              help="nodes per axis over the scene's bounds (memory: 4 N^3 bytes served, 2 N^3 on disk)")
    points: int = setting(distance_table.HELD_OUT_POINTS, min=100, max=10_000_000, metavar="POINTS",
                          help="held-out points of each of the two sets that set and check the margin")
    seed: int = setting(0, metavar="SEED", help="seed of the held-out points")

    def __post_init__(self) -> None:
        check(self)


def main_table(argv: list[str] | None = None) -> int:
    """`nerfgrad table NAME`: see nerfgrad.pipeline.table."""
    a, _ = parse(TableCommand, argv, prog="nerfgrad table", description=__doc__.split("\n\n")[0])
    from nerfgrad.pipeline.table import stamp
    from nerfgrad.scene import SceneError, default_scenes_dir

    try:
        record = stamp(a.scenes or default_scenes_dir(), a.scene, a.resolution, a.seed, a.points)
    except (SceneError, OSError) as e:
        print(f"nerfgrad table: {e}", file=sys.stderr)
        return 2
    print(json.dumps(record, indent=2))
    return 0
