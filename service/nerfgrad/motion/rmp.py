"""Riemannian Motion Policies for a point robot, and batched rollouts: pure torch, no I/O.

The paper's planner (docs/rmp.md): a goal attractor plus the obstacle-avoidance
policy of Ratliff et al. (arXiv 1801.02854, App. J), combined by ``resolve``. One policy
evaluation needs only the obstacle distance d(x) and its gradient at the robot's position,
i.e. one forward and one backward pass of the scene's network; everything here is batched
over B robots so that many robots cost one network call.

Units and signs (the contract, also stated in the API schemas):
- positions: world (scene) units; velocities: units/s; accelerations: units/s^2; dt: seconds.
- d: obstacle distance in world units, positive in free space, <= 0 on or inside an obstacle
  (a distance clamped at a minimum, like the scene's bisection distance, never reaches 0:
  ``rollout`` takes that minimum as ``collision_distance``).
- grad_d: the gradient of d, pointing AWAY from the nearest obstacle (grad d = -dlambda/dx in
  the paper, where the logit lambda grows toward obstacles). n = grad_d / |grad_d|. A zero
  gradient (e.g. beyond the scene's trained radius range) means "no obstacle direction": the
  obstacle policy is then silent.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass, fields
from dataclasses import replace as dc_replace
from typing import Callable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from nerfgrad.model.fields import DistanceAndGradient


class RmpInputError(ValueError):
    """Bad motion-policy input: an unknown parameter, a wrong type, shape, non-finite or
    out-of-range value; ``field`` names the offender (e.g. "params.goal_c", "dt").

    A plain ValueError: this module is the math and knows nothing of a service. The data plane
    (:class:`nerfgrad.serving.motion.MotionService`) turns it into the service's InvalidArgument
    (REST 422 / gRPC INVALID_ARGUMENT) with the same message and field; the scene loader into a
    SceneError.
    """

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Range:
    """The interval [lo, hi] (or (lo, hi] with ``open_lo``) that a request's number must lie in, with its unit.

    Why every number has both ends: an unbounded parameter is an overflow waiting (a goal gain
    of 1e39 is inf in float32 and NaN after the resolve; a dt of 1e-300 makes the stall window a
    301-digit integer). The ranges are generous for real robots in any unit system (metres or
    millimetres), and tight enough that the policy's float32 arithmetic stays finite at their
    ends. These tables are the one source of the motion bounds: :mod:`nerfgrad.validation`
    re-exports them, the REST schema and docs/architecture.md state them.
    """

    lo: float
    hi: float
    unit: str
    open_lo: bool = False  # (lo, hi]: lo itself excluded

    def describe(self) -> str:
        return f"in {'(' if self.open_lo else '['}{self.lo:g}, {self.hi:g}] {self.unit}"

    def contains(self, v: float) -> bool:
        return (self.lo < v if self.open_lo else self.lo <= v) and v <= self.hi

    def check(self, v: object, name: str, field: str, what: str = "") -> float:
        """``v`` as a float, or RmpInputError naming ``field``: not a number, not finite, or out of range."""
        label = f"{what}{name!r}" if what else name
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, numbers.Real):
            raise RmpInputError(f"{label} must be a number, got {type(v).__name__} {v!r}", field=field)
        if not math.isfinite(v):
            raise RmpInputError(f"{label} must be finite, got {v!r}", field=field)
        if not self.contains(v):
            raise RmpInputError(f"{label} must be {self.describe()}, got {v!r}", field=field)
        return float(v)


_LENGTH = Range(1e-6, 1e6, "world units")
#: Each RmpParams field's range (what a request's ``params`` may set; scene.json's ``rmp`` too).
PARAM_RANGES: dict[str, Range] = {
    "goal_alpha": Range(0.0, 1e6, "units/s^2"),
    "goal_beta": Range(0.0, 1e6, "1/s"),
    "goal_c": _LENGTH,
    "goal_weight": Range(0.0, 1e6, "(dimensionless)"),
    "goal_weight_near": Range(0.0, 1e6, "(dimensionless)"),
    "goal_sigma": _LENGTH,
    "obstacle_eta_rep": Range(0.0, 1e6, "units/s^2"),
    "obstacle_nu_rep": _LENGTH,
    "obstacle_eta_damp": Range(0.0, 1e6, "1/units"),
    "obstacle_nu_damp": _LENGTH,
    "obstacle_eps_damp": Range(1e-6, 1e6, "(dimensionless)"),
    "obstacle_c": Range(1e-6, 1e6, "units/s^2"),
    "obstacle_r": _LENGTH,
    "dt": Range(1e-4, 1.0, "s"),
}
#: A rollout's control period (the parameters' ``dt`` or a request's own): 10 kHz to 1 Hz.
DT_RANGE = PARAM_RANGES["dt"]
#: A rollout's goal tolerance ("reached" within it): any positive length (nothing overflows with
#: a tiny one; below float32's resolution it is simply never met).
TOLERANCE_RANGE = Range(0.0, 1e6, "world units", open_lo=True)
#: The most control steps one rollout may take (a 100 Hz robot for 16 minutes).
MAX_STEPS = 100_000
#: The largest exponent of the repulsion exp(-d/nu_rep): only a distance deep inside an obstacle
#: (d < -40 nu_rep, which a signed logit distance can reach) meets it, where exp would otherwise
#: overflow float32 (beyond e^88) and the resolve would turn inf into NaN.
MAX_REPULSION_EXPONENT = 40.0


@dataclass(frozen=True)
class RmpParams:
    """Every tunable number of the goal attractor, the obstacle policy and the integrator.

    Defaults are tuned for the Lego scene (about 2.5 world units across, the network's trained
    radius range about [0.0075, 0.375] units); ``scene.json`` carries each scene's own defaults
    and a request may override any of them (``replace``). Dimensions are given per field; every
    field must lie in its :data:`PARAM_RANGES` range (RmpInputError naming ``params.<field>``).

    Why these values (the MAV release's are for scenes of tens of metres, see rmp.md):
    - Tuned on the Lego scene with ``nerfgrad eval-planning lego`` (200 seeded pairs, ground-truth
      judge; reports/planning-lego.md). Nearly every failure is "stalled": the robot rests on a
      flat (or concave) face with the goal straight behind it, where the goal's tangential pull
      points back to the goal's projection on the face, a stable equilibrium of any purely
      reactive attractor + repulsor pair. No parameter removes it; light damping lets robots
      arrive with tangential momentum and swing past the face's edge. goal_alpha = goal_beta =
      1.5 reached 81.5% / 76% of the pairs of seeds 0 / 1 with no ground-truth collision, against
      73.5% / 68% for a well-damped attractor (alpha 4, beta 8); alpha = beta = 1 gave 83% / 79.5%
      but paths 1.5x the straight line at the median (1.29x here). Stronger or longer-range
      repulsion, a larger influence radius, other damper gains or goal weights changed the rate by
      at most 2-3 points, or cost ground-truth clearance.
    - The price: the attractor is underdamped near the goal (spring alpha/(c ln 2) ~ 11 s^-2,
      damping ratio ~0.23), so a robot arriving at cruise speed overshoots by ~0.15 units before
      it settles; a request that wants a well-damped stop can send goal_alpha 4, goal_beta 8.
    - Cruise speed alpha/beta = 1 unit/s and dt = 0.02 s: 2 cm per control step, a 3-unit
      crossing in ~150 steps; beta*dt = 0.03 keeps the explicit step well inside stability.
    - r = 0.3 lies inside the trained radius range (max 0.375), so the metric never acts on a
      clamped distance; the repulsion decays over nu_rep = 0.08 and is strong at contact
      (eta_rep = 30 >> goal_weight*alpha = 1.5). Pushed straight into a face at full goal pull,
      the robot stands off where w_r(d) alpha_rep(d) = alpha, about 0.14 units: a margin for
      distance errors of a few hundredths.
    - The damper (up to eta_damp/eps_damp = 400 /unit at contact) brakes only approach speed.
    - goal_weight_near = 20 within goal_sigma = 0.1 of the goal: with the rollout guide
      (nerfgrad.motion.guide) every remaining failure was a robot settling short of a goal that sits
      0.10-0.14 units from a surface, where alpha_rep (8.6 at d = 0.1) outweighs the attractor;
      seed 1 of eval-planning went from 94.5% to 100% reached, with no ground-truth collision.
    """

    # Goal attractor: f = alpha * s(goal - x) - beta * xd, A = weight * I.
    goal_alpha: float = 1.5  # units/s^2: the attractor's acceleration far from the goal
    goal_beta: float = 1.5  # 1/s: velocity damping; cruise speed is alpha/beta = 1 unit/s
    goal_c: float = 0.2  # units: soft-normalisation scale; the pull fades inside ~c ln2 of the goal
    goal_weight: float = 1.0  # dimensionless: A_goal = goal_weight * I far from the goal
    # dimensionless: A_goal's weight at the goal itself, blended in over goal_sigma (RMPflow's goal
    # metric, rmp.md "Related formulations"): lets a goal near a surface win against the repulsion
    goal_weight_near: float = 20.0
    goal_sigma: float = 0.1  # units: how far from the goal goal_weight_near acts (Gaussian width)
    # Obstacle avoidance (Ratliff et al. App. J, as in the reactive_avoidance release).
    obstacle_eta_rep: float = 30.0  # units/s^2: repulsion at contact, alpha_rep = eta_rep exp(-d/nu_rep)
    obstacle_nu_rep: float = 0.08  # units: decay length of the repulsion
    obstacle_eta_damp: float = 40.0  # 1/units: damping gain, alpha_damp = eta_damp / (d/nu_damp + eps)
    obstacle_nu_damp: float = 0.1  # units: length scale of the damping
    obstacle_eps_damp: float = 0.1  # dimensionless: caps the damping gain at eta_damp/eps at contact
    obstacle_c: float = 0.2  # units/s^2: soft-normalisation scale of f_obs inside the metric
    obstacle_r: float = 0.3  # units: influence radius, the metric is exactly zero for d > r
    # Integrator.
    dt: float = 0.02  # s: control period of rollouts (semi-implicit Euler)

    def __post_init__(self) -> None:
        for name in self.names():
            v = PARAM_RANGES[name].check(getattr(self, name), name, f"params.{name}", what="RMP parameter ")
            object.__setattr__(self, name, v)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, object], partial: bool = False) -> "RmpParams":
        """Build from a JSON object. ``partial=False`` (scene.json) requires every key;
        ``partial=True`` fills missing keys from the class defaults."""
        if not isinstance(data, Mapping):
            raise RmpInputError(f"RMP parameters must be a JSON object, got {type(data).__name__}", field="params")
        cls._check_keys(data)
        if not partial:
            missing = [k for k in cls.names() if k not in data]
            if missing:
                raise RmpInputError(f"RMP parameters are missing {missing}", field="params")
        return cls(**data)  # type: ignore[arg-type]

    def replace(self, overrides: Mapping[str, object] | None) -> "RmpParams":
        """A copy with a request's overrides applied; unknown keys and bad values are rejected."""
        if not overrides:
            return self
        if not isinstance(overrides, Mapping):
            raise RmpInputError(f"RMP parameters must be a JSON object, got {type(overrides).__name__}",
                                field="params")
        self._check_keys(overrides)
        return dc_replace(self, **overrides)  # type: ignore[arg-type]

    @classmethod
    def for_scene(cls, scene_defaults: Mapping[str, object] | None,
                  overrides: Mapping[str, object] | None = None) -> "RmpParams":
        """A scene's parameters (scene.json's complete ``rmp`` object; empty: these class
        defaults) with a request's overrides applied."""
        base = cls.from_dict(scene_defaults) if scene_defaults else cls()
        return base.replace(overrides)

    def check_influence_radius(self, max_distance: float) -> "RmpParams":
        """Reject an influence radius beyond the largest distance the scene resolves (its trained
        radius range for the bisection distance, which is clamped there): beyond it the metric
        would act on a clamped, constant distance."""
        if self.obstacle_r > max_distance:
            raise RmpInputError(f"RMP parameter 'obstacle_r' = {self.obstacle_r} exceeds the largest distance the "
                                f"scene resolves, {max_distance} world units", field="params.obstacle_r")
        return self

    @classmethod
    def _check_keys(cls, data: Mapping[str, object]) -> None:
        unknown = sorted(str(k) for k in data if k not in cls.names())
        if unknown:
            raise RmpInputError(f"unknown RMP parameter(s) {unknown}; known: {list(cls.names())}", field="params")


# ----------------------------------------------------------------------------------------------
# The policies. Shapes: vectors (..., 3), metrics (..., 3, 3), scalars (...,).


def soft_h(z: torch.Tensor, c: float) -> torch.Tensor:
    """h(z) = z + c log(1 + exp(-2 c z)), written with softplus so it never overflows."""
    return z + c * F.softplus(-2.0 * c * z)


def soft_normalize(v: torch.Tensor, c: float) -> torch.Tensor:
    """s(v) = v / h(|v|): like v/|v| far from 0, smooth (and 0) at 0 since h(0) = c ln 2 > 0."""
    return v / soft_h(torch.linalg.vector_norm(v, dim=-1, keepdim=True), c)


def unit_normal(grad_d: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """n = grad d / |grad d|, pointing away from obstacles; 0 where the gradient vanishes."""
    norm = torch.linalg.vector_norm(grad_d, dim=-1, keepdim=True)
    return torch.where(norm > eps, grad_d / norm.clamp_min(eps), torch.zeros_like(grad_d))


def goal_policy(x: torch.Tensor, xd: torch.Tensor, goal: torch.Tensor,
                params: RmpParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Goal attractor: f = alpha s(goal - x) - beta xd, A = w(x) I with
    w = goal_weight + (goal_weight_near - goal_weight) exp(-|goal - x|^2 / (2 goal_sigma^2)).

    rmp.md's attractor has a constant metric (goal_weight_near = goal_weight). Why the blend: a
    goal a tenth of a unit from a surface sits inside the obstacle policy's reach, whose
    repulsion there outweighs a constant-weight attractor, so the robot settles short of the goal
    ("stalled"); weighting the attractor up within ~goal_sigma of the goal (as RMPflow's goal
    metric does) lets it arrive, while far from the goal nothing changes."""
    e = goal - x
    f = params.goal_alpha * soft_normalize(e, params.goal_c) - params.goal_beta * xd
    w = params.goal_weight + (params.goal_weight_near - params.goal_weight) * torch.exp(
        -(e * e).sum(-1) / (2 * params.goal_sigma ** 2))
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    A = w[..., None, None] * eye
    return f, A


def obstacle_weight(d: torch.Tensor, r: float) -> torch.Tensor:
    """w_r(d) = d^2/r^2 - 2d/r + 1 = (1 - d/r)^2 for d <= r, exactly 0 beyond r."""
    return torch.where(d <= r, (1.0 - d / r) ** 2, torch.zeros_like(d))


def obstacle_policy(xd: torch.Tensor, d: torch.Tensor, grad_d: torch.Tensor,
                    params: RmpParams) -> tuple[torch.Tensor, torch.Tensor]:
    """Obstacle avoidance for one obstacle term per (..., 3) state.

    f = alpha_rep(d) n - alpha_damp(d) max(0, -xd.n) (n n^T) xd: repulsion along n, plus damping
    of the velocity component toward the obstacle only (moving away is not braked).
    A = w_r(d) s(f) s(f)^T: acts only along the obstacle force and fades to 0 at d = r.
    """
    n = unit_normal(grad_d)
    # d < 0 (inside an obstacle, signed distances only): the exponent is capped where exp would
    # overflow, and the damping gain stays at its contact value (a negative denominator would flip
    # its sign, a zero one make it inf). For d >= 0 both are the formulas above, bit for bit.
    alpha_rep = params.obstacle_eta_rep * torch.exp((-d / params.obstacle_nu_rep).clamp(max=MAX_REPULSION_EXPONENT))
    alpha_damp = params.obstacle_eta_damp / (d.clamp(min=0) / params.obstacle_nu_damp + params.obstacle_eps_damp)
    vn = (xd * n).sum(-1)  # velocity along n; negative means approaching the obstacle
    toward = torch.clamp(-vn, min=0.0)
    # (n n^T) xd = vn n
    f = alpha_rep[..., None] * n - (alpha_damp * toward * vn)[..., None] * n
    sf = soft_normalize(f, params.obstacle_c)
    A = obstacle_weight(d, params.obstacle_r)[..., None, None] * (sf[..., :, None] * sf[..., None, :])
    return f, A


def resolve(policies: Sequence[tuple[torch.Tensor, torch.Tensor]], positive_definite: bool = False) -> torch.Tensor:
    """xdd = pinv(sum_i A_i) sum_i A_i f_i (point robot: every task map is the identity).

    ``positive_definite=True`` promises that the summed metric is positive definite (e.g. one
    policy has A = w I with w > 0): then pinv(A) = A^-1 and a linear solve gives the same
    answer about 10x faster than the batched pseudo-inverse.
    """
    if not policies:
        raise ValueError("resolve needs at least one (f, A) policy")
    A_sum = sum(A for _, A in policies)
    Af_sum = sum((A @ f[..., None])[..., 0] for f, A in policies)
    if not positive_definite:
        return _pinv_solve(A_sum, Af_sum)
    xdd = torch.linalg.solve_ex(A_sum, Af_sum[..., None])[0][..., 0]
    # positive definite on paper, but float32 can still find it singular (a goal weight of 1e-6
    # beside an obstacle metric of 1e6; a zero pivot makes the answer inf or NaN): those robots
    # get the pseudo-inverse's answer
    if not bool(torch.isfinite(xdd).all()):
        xdd = torch.where(torch.isfinite(xdd).all(-1, keepdim=True), xdd, _pinv_solve(A_sum, Af_sum))
    return xdd


def _pinv_solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """pinv(A) b for symmetric PSD metrics A (..., 3, 3).

    pinv inverts each singular value: a metric of a tiny force (s(f) ~ 1e-21, s s^T below
    float32's normal range) would give inf, and inf * 0 NaN, where the answer is finite. Both
    sides are scaled by a power of two near the metric's size first, which is exact in floating
    point (the same bits wherever nothing was out of range) and brings its entries near 1."""
    _, exponent = torch.frexp(A.abs().amax(dim=(-2, -1)))  # 0 for an all-zero metric: scale 1
    scale = torch.ldexp(torch.ones_like(A[..., 0, 0]), (-exponent).clamp(-126, 126))  # a normal float32
    return (torch.linalg.pinv(A * scale[..., None, None], hermitian=True) @ (b * scale[..., None])[..., None])[..., 0]


def rmp_step(x: torch.Tensor, xd: torch.Tensor, goal: torch.Tensor, d: torch.Tensor,
             grad_d: torch.Tensor, params: RmpParams) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One policy evaluation for B robots: the next acceleration (B,3) in units/s^2.

    x, xd, goal: (B,3) (goal may be (3,) and broadcast). d: (B,) distances and grad_d: (B,3)
    gradients at x, pointing away from obstacles; or (B,K) and (B,K,3) for K obstacle terms
    per robot (several query points), whose policies are all summed. Returns the acceleration
    and ``info`` with each policy's force and metric and the normal used.
    """
    goal = torch.as_tensor(goal, dtype=x.dtype, device=x.device).expand_as(x)
    f_goal, A_goal = goal_policy(x, xd, goal, params)
    if d.dim() == x.dim():  # (B,K): K obstacle terms per robot
        f_obs, A_obs = obstacle_policy(xd[..., None, :], d, grad_d, params)
        obstacles = [(f_obs[..., k, :], A_obs[..., k, :, :]) for k in range(d.shape[-1])]
    else:
        f_obs, A_obs = obstacle_policy(xd, d, grad_d, params)
        obstacles = [(f_obs, A_obs)]
    # A_goal = w I with w > 0 makes the summed metric positive definite (A_obs is PSD)
    xdd = resolve([(f_goal, A_goal), *obstacles], positive_definite=min(params.goal_weight, params.goal_weight_near) > 0)
    info = {"f_goal": f_goal, "A_goal": A_goal, "f_obstacle": f_obs, "A_obstacle": A_obs,
            "normal": unit_normal(grad_d)}
    return xdd, info


# ----------------------------------------------------------------------------------------------
# Rollouts.

#: points (N,3) float32 world units -> (d (N,) world units, grad_d (N,3) pointing away from obstacles)
#: (segment starts (N,3), segment ends (N,3)) -> bool (N,): True where the segment hits an obstacle
SegmentCheck = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

#: ``(robot indices (n,), positions (n,3)) -> (attractor targets (n,3), remaining path length (n,))``
Guide = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]

#: Terminal states of a robot, in the priority used when several hold at once.
STATUSES = ("collided", "reached", "stalled", "max_steps")


@dataclass
class RolloutResult:
    """B robots, S = the most steps any robot took. Histories are padded with NaN after a
    robot's last state (``trajectory(i)`` gives one robot's unpadded arrays).

    positions, velocities: (B, S+1, 3), the state at each evaluation t = 0..steps.
    accelerations: (B, S, 3), the acceleration applied from t to t+1.
    distance: (B, S+1), d(x_t) as returned by distance_and_gradient (world units).
    min_clearance: (B,) the smallest of those distances; path_length: (B,) world units;
    steps: (B,) integration steps taken; status: one of STATUSES per robot.
    """

    positions: torch.Tensor | None
    velocities: torch.Tensor | None
    accelerations: torch.Tensor | None
    distance: torch.Tensor | None
    final_position: torch.Tensor
    final_velocity: torch.Tensor
    min_clearance: torch.Tensor
    path_length: torch.Tensor
    steps: torch.Tensor
    status: list[str]
    calls: int  # how many times distance_and_gradient was called (one per control step)

    def trajectory(self, i: int) -> dict[str, torch.Tensor]:
        if self.positions is None:
            raise ValueError("rollout ran with record=False: no histories")
        k = int(self.steps[i])
        return {"positions": self.positions[i, : k + 1], "velocities": self.velocities[i, : k + 1],
                "accelerations": self.accelerations[i, :k], "distance": self.distance[i, : k + 1]}


def _as_states(name: str, v: object, dtype: torch.dtype) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(v, dtype=np.float64) if not isinstance(v, torch.Tensor) else v)
    t = t.to(dtype)
    if t.dim() == 1:
        t = t[None]
    if t.dim() != 2 or t.shape[1] != 3:
        raise RmpInputError(f"{name} must have shape (3,) or (B,3), got {tuple(t.shape)}", field=name)
    if not torch.isfinite(t).all():
        raise RmpInputError(f"{name} must be finite", field=name)
    return t


def _broadcast(name: str, t: torch.Tensor, B: int) -> torch.Tensor:
    if t.shape[0] not in (1, B):
        raise RmpInputError(f"{name} must have shape (3,) or ({B},3), got {tuple(t.shape)}", field=name)
    return t.expand(B, 3)


def check_rollout_settings(*, dt: object, max_steps: object = 2000, tolerance: object = 0.05,
                           speed_tolerance: object = 0.1, stall_time: object = 5.0, stall_progress: object = 0.01,
                           collision_distance: object = 0.0) -> None:
    """:func:`rollout`'s rules for its settings (RmpInputError naming the setting), on their own so
    that a caller can reject a bad request before it spends anything on it: dt in
    :data:`DT_RANGE`, tolerance in :data:`TOLERANCE_RANGE`, max_steps an integer in
    0..:data:`MAX_STEPS`; speed_tolerance and stall_time finite and > 0, stall_progress finite
    and >= 0, collision_distance finite (those four are the caller's own, never a request's)."""
    DT_RANGE.check(dt, "dt", "dt")
    TOLERANCE_RANGE.check(tolerance, "tolerance", "tolerance")
    for name, v in (("speed_tolerance", speed_tolerance), ("stall_time", stall_time),
                    ("stall_progress", stall_progress), ("collision_distance", collision_distance)):
        kind = {"stall_progress": "non-negative ", "collision_distance": ""}.get(name, "positive ")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or \
                (kind == "positive " and not v > 0) or (kind == "non-negative " and not v >= 0):
            raise RmpInputError(f"{name} must be a finite {kind}number, got {v!r}", field=name)
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or not 0 <= max_steps <= MAX_STEPS:
        raise RmpInputError(f"'max_steps' must be an integer in 0..{MAX_STEPS}, got {max_steps!r}", field="max_steps")


def rollout(distance_and_gradient: DistanceAndGradient, start: object, goal: object,
            params: RmpParams = RmpParams(), *, dt: float | None = None, max_steps: int = 2000,
            tolerance: float = 0.05, speed_tolerance: float = 0.1, stall_time: float = 5.0,
            stall_progress: float = 0.01, collision_distance: float = 0.0, start_velocity: object | None = None,
            collision_check: SegmentCheck | None = None, record: bool = True,
            on_step: Callable[[int, int], object] | None = None,
            guide: Guide | None = None,
            dtype: torch.dtype = torch.float32) -> RolloutResult:
    """Drive B point robots from ``start`` to ``goal`` with the resolved RMP, semi-implicit Euler:
    a = xdd(x, xd); xd += a dt; x += xd dt.

    Each control step makes exactly one ``distance_and_gradient`` call, on all robots still
    moving (plus one at the final state, for the terminal checks): calls = max(steps) + 1.
    Terminal checks on each evaluated state x_t, in this priority:
      - "collided": d(x_t) <= collision_distance (0 for a signed distance; a distance that is
        clamped at a minimum, like the bisection distance at the scene's smallest trained
        radius, needs that minimum here), or ``collision_check`` flagged the segment that led
        to x_t;
      - "reached": |x_t - goal| < tolerance (units) and |xd_t| < speed_tolerance (units/s);
      - "stalled": the best distance to the goal so far has not improved by at least
        ``stall_progress`` units during the last ceil(stall_time/dt) steps;
      - "max_steps": t == max_steps.
    A stopped robot is no longer integrated nor queried. ``on_step(t, robots_moving)`` is called
    after each step (e.g. to drive a progress bar: this module does no I/O itself).

    ``guide`` (e.g. :class:`nerfgrad.motion.guide.PathFollower`): per step, the goal attractor pulls at
    the guide's target instead of the goal, and "stalled" watches the guide's remaining path
    length instead of the straight distance to the goal. "reached" is always about the goal.
    """
    dt = params.dt if dt is None else dt
    check_rollout_settings(dt=dt, max_steps=max_steps, tolerance=tolerance, speed_tolerance=speed_tolerance,
                           stall_time=stall_time, stall_progress=stall_progress, collision_distance=collision_distance)
    x = _as_states("start", start, dtype).clone()
    B = x.shape[0]
    g_all = _broadcast("goal", _as_states("goal", goal, dtype), B)
    v = torch.zeros_like(x) if start_velocity is None else \
        _broadcast("start_velocity", _as_states("start_velocity", start_velocity, dtype), B).clone()
    # never more than the steps there are: a huge stall_time/dt would not fit a tensor comparison
    window = min(max(1, math.ceil(stall_time / dt - 1e-9)), max_steps + 1)

    active = torch.ones(B, dtype=torch.bool)
    steps = torch.zeros(B, dtype=torch.long)
    code = torch.full((B,), -1, dtype=torch.long)
    min_clear = torch.full((B,), math.inf, dtype=dtype)
    path_len = torch.zeros(B, dtype=dtype)
    best = torch.full((B,), math.inf, dtype=dtype) if guide is not None else torch.linalg.vector_norm(x - g_all, dim=-1)
    last_progress = torch.zeros(B, dtype=torch.long)
    hit = torch.zeros(B, dtype=torch.bool)
    hist_x: list[torch.Tensor] = []
    hist_v: list[torch.Tensor] = []
    hist_d: list[torch.Tensor] = []
    hist_a: list[torch.Tensor] = []
    nan3 = torch.full((B, 3), math.nan, dtype=dtype)
    calls = 0
    for t in range(max_steps + 1):
        idx = active.nonzero().squeeze(1)
        if idx.numel() == 0:
            break
        xa, va, ga = x[idx], v[idx], g_all[idx]
        d, grad = distance_and_gradient(xa)
        calls += 1
        d = torch.as_tensor(d).to(dtype).reshape(-1)
        grad = torch.as_tensor(grad).to(dtype)
        if d.shape != (idx.numel(),) or grad.shape != (idx.numel(), 3):
            raise ValueError(f"distance_and_gradient must return (N,) and (N,3) for N={idx.numel()} points, "
                             f"got {tuple(d.shape)} and {tuple(grad.shape)}")
        if not (torch.isfinite(d).all() and torch.isfinite(grad).all()):
            raise ValueError(f"distance_and_gradient returned non-finite values at step {t}")
        if record:
            for hist, val in ((hist_x, xa), (hist_v, va)):
                frame = nan3.clone()
                frame[idx] = val
                hist.append(frame)
            frame_d = torch.full((B,), math.nan, dtype=dtype)
            frame_d[idx] = d
            hist_d.append(frame_d)
        min_clear[idx] = torch.minimum(min_clear[idx], d)
        gdist = torch.linalg.vector_norm(xa - ga, dim=-1)
        if guide is not None:
            target, togo = guide(idx, xa)
        else:
            target, togo = ga, gdist
        improved = togo < best[idx] - stall_progress
        best[idx] = torch.where(improved, togo, best[idx])
        last_progress[idx] = torch.where(improved, torch.full_like(last_progress[idx], t), last_progress[idx])
        collided = (d <= collision_distance) | hit[idx]
        reached = (gdist < tolerance) & (torch.linalg.vector_norm(va, dim=-1) < speed_tolerance)
        stalled = (t - last_progress[idx]) >= window
        timeout = torch.full_like(collided, t == max_steps)
        c = torch.full_like(last_progress[idx], -1)
        for k, cond in reversed(list(enumerate((collided, reached, stalled, timeout)))):
            c = torch.where(cond, torch.full_like(c, k), c)
        stop = c >= 0
        code[idx[stop]] = c[stop]
        active[idx[stop]] = False
        go = ~stop
        ig = idx[go]
        if on_step is not None:
            on_step(t, int(ig.numel()))
        if ig.numel() == 0:
            continue
        xg, vg = xa[go], va[go]
        a, _ = rmp_step(xg, vg, target[go], d[go], grad[go], params)
        v_new = vg + a * dt
        x_new = xg + v_new * dt
        if record:
            frame = nan3.clone()
            frame[ig] = a
            hist_a.append(frame)
        if collision_check is not None:
            hit[ig] = torch.as_tensor(collision_check(xg, x_new)).to(torch.bool).reshape(-1)
        path_len[ig] += torch.linalg.vector_norm(x_new - xg, dim=-1)
        x[ig] = x_new
        v[ig] = v_new
        steps[ig] += 1

    S = int(steps.max()) if B else 0
    stack = (lambda h, shape: torch.stack(h, dim=1) if h else torch.empty(shape, dtype=dtype))
    return RolloutResult(
        positions=stack(hist_x, (B, 0, 3))[:, : S + 1] if record else None,
        velocities=stack(hist_v, (B, 0, 3))[:, : S + 1] if record else None,
        accelerations=stack(hist_a, (B, 0, 3))[:, :S] if record else None,
        distance=stack(hist_d, (B, 0))[:, : S + 1] if record else None,
        final_position=x, final_velocity=v, min_clearance=min_clear, path_length=path_len,
        steps=steps, status=[STATUSES[int(k)] for k in code], calls=calls)
