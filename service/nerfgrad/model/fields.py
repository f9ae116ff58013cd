"""The three shapes of a distance field that the project passes around, named once.

Each says what a caller gets and in which units, so that a planner, a trainer and an evaluator
handing fields to one another cannot confuse a numpy field with a torch one, or a distance with
a distance-and-gradient. Lengths are world units; every gradient points away from obstacles
(the direction in which the distance grows).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

#: points (N, 3) float32 tensor -> (distance (N,), gradient (N, 3)) tensors: what a control step needs
#: (the engine's ``distance_and_gradient``, an analytic field in tests and evaluation).
DistanceAndGradient = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]

#: points (N, 3) numpy -> distance (N,) numpy: what a path search samples on a grid (no gradient).
DistanceField = Callable[[np.ndarray], np.ndarray]

#: (points (N, 3) tensor, need_grad) -> (distance (N,), gradient (N, 3) or None): a head's distance
#: method as the build evaluates it (bisection, calibrated logit, regression baseline).
DistanceMethod = Callable[[torch.Tensor, bool], tuple[torch.Tensor, "torch.Tensor | None"]]
