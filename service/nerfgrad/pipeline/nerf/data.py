"""The data set as the NeRF commands take it: ``--data DIR`` (or $NERFGRAD_DATA), and the names
the trainer, the evaluation and the bake import from here.

The reader is :func:`nerfgrad.pipeline.nerf.datasets.read_dataset`, one entry point for the
NeRF-synthetic layout and nerfstudio / Instant-NGP ``transforms.json``; this module re-exports
what its callers have always imported from it (``load_split``, ``camera_rays``, ...), so they
keep working unchanged.
"""

from __future__ import annotations

from typing import Any

from nerfgrad.pipeline.nerf.datasets import DATASET_SOURCE, Dataset, check_dataset, load_split, read_dataset
from nerfgrad.pipeline.nerf.frames import DatasetError
from nerfgrad.pipeline.nerf.views import Views, area_downsample, camera_rays
from nerfgrad.settings import setting

__all__ = ["DATASET_SOURCE", "DATA_ENV", "Dataset", "DatasetError", "Views", "area_downsample", "camera_rays",
           "check_dataset", "data_setting", "load_split", "read_dataset"]

#: The variable the commands that read a data set take ``--data`` from when the flag is not given.
DATA_ENV = "NERFGRAD_DATA"


def data_setting() -> Any:
    """The ``data`` field of a command's config dataclass: ``--data DIR``, required, or $NERFGRAD_DATA."""
    return setting(help="the data set: a NeRF-synthetic scene folder (transforms_train.json, transforms_test.json, "
                        "e.g. data/nerf_synthetic/lego) or a nerfstudio / Instant-NGP folder (transforms.json)",
                   env=DATA_ENV, metavar="DIR")
