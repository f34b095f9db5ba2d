"""Path optimisation: the planner's trajectory optimisation with lambda_path c_traj added.

The paper's operator (section "Distribution-Aligned Planning", appendix "Path Optimization"):
with the endpoints selected, the interior waypoints minimise

    C_plan(xi) + lambda_path c_traj(xi),    q_1 = q_start, q_n = q_goal,  lambda_path = 25,000,

with the sample times fixed within a pass (t_i = (i - 1) dt, the optimiser's grid), and the
gradient of c_traj taken through the frozen encoder E_phi.

**The cached preprocessing** (appendix "Gradient computation and caching"). At fixed sample
times, resampling the waypoints to the F = 15 Hz grid, the finite differences [q | Dq | D^2 q |
D^3 q] and the channel standardisation form one affine map of the waypoints,

    x = J vec(q_{1:n}) + b,    x: the encoder input (28, N), N = floor(t_n F + 1e-9) + 1,

so its Jacobian J is constant. `preprocessing_operator` builds it once per time grid: with W
(N, n) the linear-interpolation weights of `datafarm.trajectory.resample.resample_uniform`
(obtained by resampling unit impulses, so it is that function exactly) and O_k = D^k (N, N) the
stacked `feature_operator`, channel c = 7k + j (block k, joint j) is
x[c] = (O_k W q[:, j] - mu_c) / sigma_c. J is kept factored as P = O W (4, N, n) and the scale
1 / sigma (4, 7) (the dense J would be (28 N, 7 n), 2632 x 224 for the default grid; `dense()`
gives it). Each optimiser iteration then costs one small einsum plus the encoder's forward and
backward pass: the gradient is 2 (E_phi - mu)^T Sigma^-1 dE_phi/dx J, the paper's Eq. style-grad.
The map is applied in float64 (third differences of float32 angles lose jerk precision, as in
`TrajectoryCost.embed_resampled`) and its result cast to the encoder's dtype.

`PathCost` is that ExtraCost (q (B, n, 7), t (B, n)) -> (B,): it holds one operator per grid and
builds a new one only when the number of waypoints or the sample times change (the RRT
fallback's smoothing pass uses more waypoints). It needs the model's `TrajectoryCost` (a
`ReferenceModel` or a `TrajectoryCost`); any other object with ``c_traj(q, t)`` is used as it is
(resampling inside every call).

`optimize_path` runs `plan_motion` (default seeds: straight line, via-point lifts, random
bumps; RRT-Connect fallback) with lambda_path c_traj as the extra term. For `plan_task`, pass
`path_cost(...)` as ``extra_path_cost`` with ``PlannerConfig.path_weight = lambda_path``;
`weighted_path_cost` has lambda_path folded in, for a seam that adds its cost with weight 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from datafarm.errors import ConfigError, InputError
from datafarm.planning.feasibility import AttachedObject
from datafarm.planning.geometry import Primitives
from datafarm.planning.motion import plan_motion
from datafarm.planning.rrt import RRTConfig
from datafarm.planning.trajopt import ExtraCost, TrajOptConfig, TrajOptResult
from datafarm.rates import F_HZ
from datafarm.reference.latent import TrajectoryCost
from datafarm.trajectory.features import feature_operator
from datafarm.trajectory.resample import resample_uniform

TIME_ATOL = 1e-9  # s: sample times closer than this are the same grid
NUM_BLOCKS = 4  # q, v, a, j


@dataclass(frozen=True)
class PathConfig:
    """lambda_path: weight of c_traj in the trajectory-optimisation objective (the paper's 25,000).
    fallback: use `plan_motion`'s RRT-Connect fallback when no optimised seed is feasible."""

    lambda_path: float = 25_000.0
    fallback: bool = True

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lambda_path) and self.lambda_path >= 0):
            raise ConfigError(f"PathConfig.lambda_path must be finite and >= 0, got {self.lambda_path}")


# ---------------------------------------------------------------- the affine preprocessing


def resampling_matrix(t: Tensor, fs: float) -> Tensor:
    """W (N, n) float64 with resample_uniform(q, t) = W q for waypoint times t (n,): the resampler
    applied to the n unit impulses."""
    n = t.shape[0]
    impulses = torch.eye(n, dtype=torch.float64, device=t.device)[:, :, None]  # (n, n, 1)
    q_res, mask = resample_uniform(impulses.expand(n, n, 7), t.double().expand(n, n), fs=fs)  # (n, N, 7)
    assert bool(mask.all())
    return q_res[:, :, 0].T.contiguous()  # (N, n)


@dataclass(frozen=True, eq=False)
class AffinePreprocess:
    """The encoder input x (B, 28, N) = J vec(q) + b of waypoints q (B, n, 7) at the times t (n,).

    P: (4, N, n) = [I; D; D^2; D^3] W, the features of each joint from its waypoints; scale,
    offset: (4, 7) = 1 / sigma_c and -mu_c / sigma_c of channel c = 7 k + j. All float64.
    """

    t: Tensor
    P: Tensor
    scale: Tensor
    offset: Tensor

    @property
    def num_waypoints(self) -> int:
        return int(self.P.shape[2])

    @property
    def num_frames(self) -> int:
        return int(self.P.shape[1])

    def apply(self, q: Tensor) -> Tensor:
        """x (B, 28, N) float64 of waypoints q (B, n, 7); differentiable in q."""
        y = torch.einsum("kti,bij->bkjt", self.P, q.to(self.P))  # (B, 4, 7, N)
        x = y * self.scale[..., None] + self.offset[..., None]
        return x.reshape(q.shape[0], NUM_BLOCKS * 7, self.num_frames)  # (B, 28, N)

    def dense(self) -> tuple[Tensor, Tensor]:
        """J (28 N, 7 n) and b (28 N,), rows channel-major (c N + frame), columns waypoint-major (7 i + j)."""
        eye = torch.eye(7, dtype=self.P.dtype, device=self.P.device)
        J = torch.einsum("kti,jl,kj->kjtil", self.P, eye, self.scale)  # (4, 7, N, n, 7)
        b = self.offset[..., None].expand(NUM_BLOCKS, 7, self.num_frames)
        return J.reshape(NUM_BLOCKS * 7 * self.num_frames, -1), b.reshape(-1)


def preprocessing_operator(
    t: Tensor, channel_mean: Tensor, channel_std: Tensor, fs: float = F_HZ
) -> AffinePreprocess:
    """The affine preprocessing of waypoints at times t (n,) (seconds, increasing), with the
    channel statistics mean, std (28,): see `AffinePreprocess`."""
    if t.ndim != 1 or t.shape[0] < 2:
        raise InputError(f"t: expected waypoint times of shape (n >= 2,), got {tuple(t.shape)}")
    t64 = t.detach().to(torch.float64)
    W = resampling_matrix(t64, fs)  # (N, n)
    D_k = torch.from_numpy(feature_operator(W.shape[0], fs)).to(W)  # (4, N, N): I, D, D^2, D^3
    mean = channel_mean.detach().to(W).reshape(NUM_BLOCKS, 7)
    std = channel_std.detach().to(W).reshape(NUM_BLOCKS, 7)
    return AffinePreprocess(t64, D_k @ W, 1.0 / std, -mean / std)


# ---------------------------------------------------------------- the extra cost


def trajectory_cost_of(model: object) -> TrajectoryCost | None:
    """The `TrajectoryCost` of a model (itself, or a `ReferenceModel`'s ``.cost``); None if it has none."""
    if isinstance(model, TrajectoryCost):
        return model
    cost = getattr(model, "cost", None)
    return cost if isinstance(cost, TrajectoryCost) else None


class PathCost:
    """c_traj of waypoints q (B, n, 7) at the times t (B, n) (the same for every row) -> (B,), in
    `dtype`, through the cached affine preprocessing and the frozen encoder (module docstring)."""

    def __init__(
        self, model: object, num_waypoints: int, dt: float, dtype: torch.dtype = torch.float32
    ) -> None:
        if num_waypoints < 2 or not (math.isfinite(dt) and dt > 0):
            raise InputError(f"path_cost: need num_waypoints >= 2 and dt > 0, got {num_waypoints}, {dt}")
        cost = trajectory_cost_of(model)
        if cost is None and not callable(getattr(model, "c_traj", None)):
            raise InputError(
                f"model: expected a TrajectoryCost or an object with c_traj, got {type(model).__name__}"
            )
        self.model, self.cost, self.dtype, self.dt = model, cost, dtype, float(dt)
        self.operators: dict[int, AffinePreprocess] = {}
        if cost is not None:
            self.operator(dt * torch.arange(num_waypoints, dtype=torch.float64))

    def grid_times(self, t: Tensor) -> Tensor:
        """The float64 times (n,) an operator is built for from times t (n,): the grid k dt when t
        is that grid up to t's rounding (float32 times of k dt can change the 15 Hz frame count
        of floor(t_n F + 1e-9) + 1), else t itself."""
        t64 = t.detach().to(device="cpu", dtype=torch.float64)
        grid = self.dt * torch.arange(t64.shape[0], dtype=torch.float64)
        eps = torch.finfo(t.dtype if t.is_floating_point() else torch.float64).eps
        tol = TIME_ATOL + 4.0 * eps * float(grid[-1])
        return grid if float((t64 - grid).abs().max()) <= tol else t64

    def operator(self, t: Tensor) -> AffinePreprocess:
        """The cached operator for waypoint times t (n,); built (and cached for n) when new."""
        assert self.cost is not None
        times = self.grid_times(t)
        op = self.operators.get(times.shape[0])
        if op is None or float((op.t.cpu() - times).abs().max()) > TIME_ATOL:
            device = self.cost.channel_mean.device
            op = preprocessing_operator(
                times.to(device), self.cost.channel_mean, self.cost.channel_std, self.cost.fs
            )
            self.operators[times.shape[0]] = op
        return op

    def _check(self, q: Tensor, t: Tensor) -> Tensor:
        """The common times (n,) of t (B, n) or (n,); raises InputError on bad shapes or dtypes."""
        if q.ndim != 3 or q.shape[-1] != 7:
            raise InputError(f"q: expected shape (B, n, 7), got {tuple(q.shape)}")
        if q.dtype != self.dtype:
            raise InputError(f"q: expected dtype {self.dtype} (the path cost's), got {q.dtype}")
        t2 = t.expand(q.shape[0], -1) if t.ndim == 1 else t
        if t2.shape != q.shape[:2]:
            raise InputError(f"t: expected shape {tuple(q.shape[:2])}, got {tuple(t.shape)}")
        if bool((t2.detach() != t2[:1].detach()).any()):
            raise InputError("t: every row must have the same sample times (they are fixed within a pass)")
        return t2[0]

    def __call__(self, q: Tensor, t: Tensor) -> Tensor:
        t0 = self._check(q, t)
        if self.cost is None:
            c: Tensor = self.model.c_traj(q, t0.expand(q.shape[0], -1))  # type: ignore[attr-defined]
            return c.to(self.dtype)
        x = self.operator(t0).apply(q.to(self.cost.channel_mean.device))  # (B, 28, N) float64
        enc_dtype = next(self.cost.encoder.parameters()).dtype
        z = self.cost.encoder.embed(x.to(enc_dtype))  # (B, d)
        return self.cost.mahalanobis_sq(z).to(device=q.device, dtype=self.dtype)


def path_cost(model: object, num_waypoints: int, dt: float, dtype: torch.dtype = torch.float32) -> ExtraCost:
    """c_traj as trajopt's ExtraCost (q (B, n, 7), t (B, n)) -> (B,) for waypoints at t_k = k dt.

    The preprocessing operator of that grid is built here, once; calls with other times or
    waypoint counts build (and cache) theirs. dtype: the optimiser's (q's, and the result's).
    """
    return PathCost(model, num_waypoints, dt, dtype)


def weighted_path_cost(
    model: object, trajopt: TrajOptConfig | None = None, config: PathConfig | None = None
) -> ExtraCost:
    """lambda_path c_traj as one ExtraCost, for a planner seam that adds its extra cost with weight 1
    (`plan_task` weights its ``extra_path_cost`` by ``PlannerConfig.path_weight``: keep that 1 then)."""
    tcfg, pcfg = trajopt or TrajOptConfig(), config or PathConfig()
    c_traj = path_cost(model, tcfg.num_waypoints, tcfg.dt, tcfg.torch_dtype)

    def cost(q: Tensor, t: Tensor) -> Tensor:
        return pcfg.lambda_path * c_traj(q, t)

    return cost


def optimize_path(
    q_start: Tensor,
    q_goal: Tensor,
    prims: Primitives,
    model: object,
    *,
    attached: AttachedObject | None = None,
    trajopt: TrajOptConfig | None = None,
    config: PathConfig | None = None,
    rrt_config: RRTConfig | None = None,
) -> TrajOptResult:
    """Trajectory optimisation of the segment q_start (7,) -> q_goal (7,) among `prims` with
    lambda_path c_traj added (endpoints fixed, times fixed at k dt), seeded as the planner seeds.

    The result's ``terms["extra"]`` is lambda_path c_traj of the returned waypoints; ``success``
    says whether they passed the planner's feasibility check (`plan_motion`).
    """
    tcfg, pcfg = trajopt or TrajOptConfig(), config or PathConfig()
    extra = path_cost(model, tcfg.num_waypoints, tcfg.dt, tcfg.torch_dtype)
    return plan_motion(
        q_start, q_goal, prims, tcfg, attached=attached, extra_cost=extra,
        extra_weight=pcfg.lambda_path, rrt_config=rrt_config, fallback=pcfg.fallback,
    )  # fmt: skip
