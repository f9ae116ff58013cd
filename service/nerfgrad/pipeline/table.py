"""Make a served scene's distance table (the accelerated path, :mod:`nerfgrad.table`) and record
it in its scene.json, as :mod:`nerfgrad.pipeline.lipschitz` records the Lipschitz bound.

The table is the head's default distance on resolution^3 nodes: the cost is that many head
evaluations, once (128^3 = 2.1 M points: about 25 s on two cores at ~85,000 points/s), written as
``table.safetensors`` (float16, 4 MiB at 128^3) beside the weights; the server only reads it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from tqdm import tqdm

from nerfgrad import table as distance_table
from nerfgrad.engine import Engine
from nerfgrad.scene import load_scene, update_scene_json


def stamp(scenes_dir: str | Path, name: str, resolution: int = distance_table.DEFAULT_RESOLUTION,
          seed: int = 0, points: int = distance_table.HELD_OUT_POINTS, progress: bool = True) -> dict[str, Any]:
    """Build ``name``'s table from its head, write it beside the weights and its record into
    scene.json's ``distance.table`` (the scene's version changes with both). Returns the record."""
    scene = load_scene(scenes_dir, name)
    engine = Engine(scene)
    lo, hi = scene.bounds.lo, scene.bounds.hi
    r_min, r_max = scene.radius_range.world
    method = scene.distance.method
    with tqdm(total=resolution ** 3, unit="pt", unit_scale=True, desc=f"table {name} {resolution}^3",
              disable=not progress) as bar:
        table, record = distance_table.build(lambda x: engine.esdf(x, method), lambda x: engine.gradient(x, method),
                                             lo, hi, floor=r_min, ceiling=r_max, resolution=resolution, seed=seed,
                                             points=points, progress=bar.update)
    record["method"] = method  # the head's method the table holds
    distance_table.save(table, Path(scenes_dir) / name)

    def put(meta: dict) -> None:
        meta["distance"]["table"] = record

    update_scene_json(scenes_dir, name, put)
    return record
