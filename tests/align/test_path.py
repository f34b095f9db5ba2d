"""Path optimisation: the cached affine preprocessing (resampling, differences, standardisation),
its agreement with c_traj, its gradient, the operator cache, and the optimised paths."""

from __future__ import annotations

import copy
import types
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import Tensor

from datafarm.align.path import (
    PathConfig,
    PathCost,
    optimize_path,
    path_cost,
    preprocessing_operator,
    resampling_matrix,
    trajectory_cost_of,
    weighted_path_cost,
)
from datafarm.errors import ConfigError, InputError
from datafarm.planning.geometry import Primitives, make_primitives, table_halfspace
from datafarm.planning.motion import plan_motion
from datafarm.planning.trajopt import TrajOptConfig, optimize_trajectory
from datafarm.reference.encoder import encoder_input
from datafarm.reference.latent import TrajectoryCost
from datafarm.robot import HOME, fk, ik
from datafarm.trajectory.resample import resample_uniform
from tests.reference.test_latent import _random_cost, trained  # noqa: F401  (module fixture)

FS = 15.0


def waypoints(rng: np.random.Generator, B: int, n: int) -> Tensor:
    """B smooth joint-space paths (B, n, 7) float64 from near HOME: a reach plus a side bump."""
    u = np.linspace(0.0, 1.0, n)[None, :, None]
    reach = rng.normal(0.0, 0.5, (B, 1, 7)) * (10 * u**3 - 15 * u**4 + 6 * u**5)
    bump = rng.normal(0.0, 0.1, (B, 1, 7)) * np.sin(np.pi * u)
    return torch.tensor(HOME + rng.normal(0.0, 0.1, (B, 1, 7)) + reach + bump)


@pytest.fixture(scope="module")
def random64() -> TrajectoryCost:
    """The paper's encoder, untrained (warmed-up BatchNorm), with a random latent Gaussian, float64."""
    return _random_cost(4, torch.float64)


@pytest.fixture(scope="module")
def tiny(trained: tuple[TrajectoryCost, dict[str, float], list[np.ndarray]]) -> TrajectoryCost:  # noqa: F811
    """The paper's encoder trained for 20 steps on 60 minimum-jerk episodes (float32)."""
    return trained[0]


def test_config_defaults_and_checks() -> None:
    assert PathConfig().lambda_path == 25_000.0 and PathConfig().fallback
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="lambda_path"):
            PathConfig(lambda_path=bad)


@pytest.mark.parametrize("uniform", [True, False])
def test_resampling_matrix_is_resample_uniform(uniform: bool) -> None:
    rng = np.random.default_rng(1)
    n = 12
    steps = np.full(n - 1, 0.2) if uniform else rng.uniform(0.05, 0.4, n - 1)
    t = torch.tensor(np.concatenate([[0.0], np.cumsum(steps)]))
    q = waypoints(rng, 3, n)
    W = resampling_matrix(t, FS)
    q15, mask = resample_uniform(q, t.expand(3, n), FS)
    assert W.shape == (q15.shape[1], n) and bool(mask.all())
    torch.testing.assert_close(torch.einsum("ki,bij->bkj", W, q), q15, rtol=0.0, atol=1e-12)
    torch.testing.assert_close(W.sum(dim=1), torch.ones(W.shape[0], dtype=torch.float64))


def test_operator_is_the_affine_preprocessing_with_a_constant_jacobian(random64: TrajectoryCost) -> None:
    rng = np.random.default_rng(2)
    n, dt = 10, 0.2
    t = dt * torch.arange(n, dtype=torch.float64)
    op = preprocessing_operator(t, random64.channel_mean, random64.channel_std, FS)
    assert op.num_waypoints == n and op.num_frames == int(np.floor((n - 1) * dt * FS + 1e-9)) + 1

    def reference(q: Tensor) -> Tensor:  # (n, 7) -> (28, N): resample, features, standardise
        q15, mask = random64.resample(q[None], t)
        return encoder_input(q15, mask, random64.channel_mean, random64.channel_std, FS)[0]

    J, b = op.dense()
    assert J.shape == (28 * op.num_frames, 7 * n) and b.shape == (28 * op.num_frames,)
    for q in waypoints(rng, 2, n):  # the Jacobian of the reference pipeline at two different paths
        jac = torch.autograd.functional.jacobian(reference, q).reshape(J.shape)
        torch.testing.assert_close(jac, J, rtol=1e-10, atol=1e-8)
        x = op.apply(q[None])[0]
        torch.testing.assert_close(x, reference(q), rtol=1e-10, atol=1e-8)
        torch.testing.assert_close(x.reshape(-1), J @ q.reshape(-1) + b, rtol=1e-10, atol=1e-8)


def test_path_cost_equals_c_traj_in_float64(
    random64: TrajectoryCost,
    tiny: TrajectoryCost,
) -> None:
    rng = np.random.default_rng(3)
    n, dt = 32, 0.2
    t = dt * torch.arange(n, dtype=torch.float64)
    q = waypoints(rng, 4, n)
    trained64 = copy.deepcopy(tiny).double()
    for model in (random64, trained64):
        c = path_cost(model, n, dt, torch.float64)(q, t.expand(4, n))
        torch.testing.assert_close(c, model.c_traj(q, t), rtol=1e-10, atol=1e-10)
    # Anything with c_traj only (no encoder to cache for) is evaluated as it is.
    plain = types.SimpleNamespace(c_traj=random64.c_traj)
    assert trajectory_cost_of(plain) is None and trajectory_cost_of(random64) is random64
    cached, generic = path_cost(random64, n, dt, torch.float64), path_cost(plain, n, dt, torch.float64)
    torch.testing.assert_close(generic(q, t.expand(4, n)), cached(q, t.expand(4, n)), rtol=1e-10, atol=1e-10)


def test_path_cost_gradient_passes_gradcheck(random64: TrajectoryCost) -> None:
    rng = np.random.default_rng(4)
    n, dt = 8, 0.2
    t = dt * torch.arange(n, dtype=torch.float64).expand(2, n)
    cost = path_cost(random64, n, dt, torch.float64)
    q = waypoints(rng, 2, n).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: cost(x, t), (q,), eps=1e-6, atol=1e-6, rtol=1e-4)
    (g,) = torch.autograd.grad(cost(q, t).sum(), q)
    (g_ref,) = torch.autograd.grad(random64.c_traj(q, t).sum(), q)
    torch.testing.assert_close(g, g_ref, rtol=1e-9, atol=1e-9)


def test_operator_is_built_once_per_grid(random64: TrajectoryCost) -> None:
    rng = np.random.default_rng(5)
    n, dt = 32, 0.2
    model32 = copy.deepcopy(random64).float()
    cost = PathCost(model32, n, dt, torch.float32)
    assert list(cost.operators) == [n]
    op = cost.operators[n]
    q = waypoints(rng, 3, n).float()
    t32 = dt * torch.arange(n, dtype=torch.float32)  # the optimiser's float32 times of k dt
    for _ in range(3):
        cost(q, t32.expand(3, n))
    assert cost.operators[n] is op and op.num_frames == 94  # 6.2 s at 15 Hz; float32 rounding ignored
    c64 = random64.c_traj(q.double(), t32.double())
    torch.testing.assert_close(cost(q, t32.expand(3, n)).double(), c64, rtol=1e-4, atol=1e-4)
    cost(waypoints(rng, 2, 40).float(), dt * torch.arange(40, dtype=torch.float32).expand(2, 40))
    assert set(cost.operators) == {n, 40} and cost.operators[n] is op  # a new grid, the old one kept
    other = torch.linspace(0.0, 5.0, n)  # other times of the same count replace that count's operator
    cost(q, other.expand(3, n))
    assert cost.operators[n] is not op and cost.operators[n].num_frames == 76


def test_path_cost_rejects_bad_input(random64: TrajectoryCost) -> None:
    n, dt = 12, 0.2
    cost = path_cost(random64, n, dt, torch.float64)
    q = waypoints(np.random.default_rng(6), 2, n)
    t = dt * torch.arange(n, dtype=torch.float64)
    with pytest.raises(InputError, match="dtype"):
        cost(q.float(), t.float().expand(2, n))
    with pytest.raises(InputError, match="same sample times"):
        cost(q, torch.stack([t, t * 1.1]))
    with pytest.raises(InputError, match=r"q: expected shape"):
        cost(q[..., :6], t.expand(2, n))
    with pytest.raises(InputError, match="TrajectoryCost or an object with c_traj"):
        path_cost(object(), n, dt)
    with pytest.raises(InputError, match="dt > 0"):
        path_cost(random64, n, 0.0)


# ---------------------------------------------------------------- optimisation


def _ik_near(p: list[float], ref: Tensor) -> Tensor:
    T = fk(ref).clone()
    T[:3, 3] = torch.tensor(p, dtype=torch.float64)
    q, ok = ik(T[None], 12)
    q = q[0][ok[0]]
    return q[torch.argmin(torch.linalg.vector_norm(q - ref, dim=1))]


@pytest.fixture(scope="module")
def table_problem() -> tuple[Tensor, Tensor, Primitives]:
    """A free-space transit over the table: TCP (0.5, 0.3, 0.15) -> (0.45, -0.3, 0.25) m."""
    home = torch.tensor(np.asarray(HOME))
    scene = make_primitives(halfspaces=[table_halfspace()])
    return _ik_near([0.5, 0.3, 0.15], home), _ik_near([0.45, -0.3, 0.25], home), scene


FAST = TrajOptConfig(num_seeds=1, iterations=40, lift_heights=())


def test_optimised_path_has_lower_c_traj_than_the_raw_one_and_stays_feasible(
    tiny: TrajectoryCost,
    table_problem: tuple[Tensor, Tensor, Primitives],
) -> None:
    cost = tiny
    qa, qb, scene = table_problem
    raw = optimize_trajectory(qa, qb, scene, FAST)
    aligned = optimize_path(qa, qb, scene, cost, trajopt=FAST, config=PathConfig(fallback=False))
    assert raw.success and aligned.success and aligned.report.feasible
    torch.testing.assert_close(aligned.q[0], qa.double(), rtol=0.0, atol=0.0)
    torch.testing.assert_close(aligned.q[-1], qb.double(), rtol=0.0, atol=0.0)
    torch.testing.assert_close(aligned.t, raw.t)
    with torch.no_grad():
        c_raw = float(cost.c_traj(raw.q[None].float(), raw.t.float())[0])
        c_aligned = float(cost.c_traj(aligned.q[None].float(), aligned.t.float())[0])
    assert c_aligned < 0.8 * c_raw
    assert aligned.terms["extra"] == pytest.approx(25_000.0 * c_aligned, rel=1e-3)
    assert "extra" not in raw.terms
    # lambda_path = 0 is the raw optimisation (the extra term adds nothing to the gradient).
    zero = optimize_path(
        qa, qb, scene, cost, trajopt=FAST, config=PathConfig(lambda_path=0.0, fallback=False)
    )
    torch.testing.assert_close(zero.q, raw.q, rtol=0.0, atol=1e-5)


def test_weighted_path_cost_is_the_planner_seam(
    tiny: TrajectoryCost,
    table_problem: tuple[Tensor, Tensor, Primitives],
) -> None:
    cost = tiny
    qa, qb, scene = table_problem
    cfg = replace(FAST, iterations=10)
    q = waypoints(np.random.default_rng(7), 2, cfg.num_waypoints).float()
    t = cfg.dt * torch.arange(cfg.num_waypoints, dtype=torch.float32).expand(2, -1)
    weighted = weighted_path_cost(cost, cfg, PathConfig(lambda_path=100.0))
    torch.testing.assert_close(weighted(q, t), 100.0 * path_cost(cost, cfg.num_waypoints, cfg.dt)(q, t))
    # The lambda-folded cost at weight 1 (a seam without a weight) equals optimize_path.
    seam = plan_motion(qa, qb, scene, cfg, extra_cost=weighted_path_cost(cost, cfg), fallback=False)
    direct = optimize_path(qa, qb, scene, cost, trajopt=cfg, config=PathConfig(fallback=False))
    torch.testing.assert_close(seam.q, direct.q, rtol=0.0, atol=1e-5)
