"""The batched analytic IK returns distinct, in-limit, FK-verified postures, and refuses bad input."""

from __future__ import annotations

import importlib
import math

import mujoco
import numpy as np
import pytest
import torch

from datafarm.errors import ConfigError, InputError
from datafarm.robot import HOME, LIMITS, TCP_SITE, fk, ik
from datafarm.robot.model import arm_qpos_indices

# `datafarm.robot.ik` is the function once the package is imported; the module is here:
ik_module = importlib.import_module("datafarm.robot.ik")
IKConfig = ik_module.IKConfig


def _random_q(rng: np.random.Generator, n: int) -> torch.Tensor:
    return torch.from_numpy(rng.uniform(LIMITS.q_min, LIMITS.q_max, size=(n, 7)))


def _top_down_poses(rng: np.random.Generator, n: int) -> torch.Tensor:
    """Top-down grasps over the table: TCP z down, random yaw, 0.02-0.25 m above the top."""
    yaw = rng.uniform(-math.pi, math.pi, n)
    T = np.tile(np.eye(4), (n, 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, :3, 0] = np.stack([c, s, 0 * c], -1)
    T[:, :3, 1] = np.stack([s, -c, 0 * c], -1)
    T[:, :3, 2] = [0.0, 0.0, -1.0]
    T[:, :3, 3] = np.stack(
        [rng.uniform(0.3, 0.75, n), rng.uniform(-0.35, 0.35, n), rng.uniform(0.02, 0.25, n)], -1
    )
    return torch.from_numpy(T)


def _check_solutions(T: torch.Tensor, q: torch.Tensor, valid: torch.Tensor, tol: float = 0.1) -> None:
    """Every valid solution reaches its pose, is in limits and distinct; valid ones come first."""
    T_fk = fk(q)  # (N, K, 4, 4)
    pos_err = (T_fk[..., :3, 3] - T[:, None, :3, 3]).norm(dim=-1)
    rot_err = (T_fk[..., :3, :3] - T[:, None, :3, :3]).flatten(-2).norm(dim=-1)  # Frobenius
    assert pos_err[valid].max() < 1e-6 and rot_err[valid].max() < 1e-6  # the closed form is exact
    q_min, q_max = torch.tensor(LIMITS.q_min), torch.tensor(LIMITS.q_max)
    assert bool(((q >= q_min) & (q <= q_max)).all(-1)[valid].all())
    assert torch.isfinite(q).all()
    counts = valid.sum(-1)
    assert bool((valid == (torch.arange(valid.shape[1]) < counts[:, None])).all())  # a prefix
    for q_i, n_i in zip(q, counts, strict=True):
        d = (q_i[:n_i, None, :] - q_i[None, :n_i, :]).abs().amax(-1) + torch.eye(int(n_i)) * 10
        assert d.numel() == 0 or d.min() > tol


def test_random_configurations_get_distinct_valid_solutions(rng: np.random.Generator) -> None:
    q_true = _random_q(rng, 300)
    T = fk(q_true)
    q, valid = ik(T)
    assert q.shape == (300, 12, 7) and valid.shape == (300, 12) and valid.dtype == torch.bool
    _check_solutions(T, q, valid)
    counts = valid.sum(-1)
    assert (counts > 0).float().mean() >= 0.98
    assert (counts >= 12).float().mean() >= 0.95


def test_top_down_tabletop_grasps_get_twelve_candidates(rng: np.random.Generator) -> None:
    T = _top_down_poses(rng, 300)
    q, valid = ik(T)
    _check_solutions(T, q, valid)
    counts = valid.sum(-1)
    reachable = counts > 0
    assert reachable.float().mean() >= 0.97
    assert (counts[reachable] >= 12).float().mean() >= 0.97


def test_solutions_agree_with_mujoco(robot_model: mujoco.MjModel, rng: np.random.Generator) -> None:
    T = fk(_random_q(rng, 5))
    q, valid = ik(T)
    data, qadr = mujoco.MjData(robot_model), arm_qpos_indices(robot_model)
    for i, k in valid.nonzero().tolist():
        data.qpos[qadr] = q[i, k].numpy()
        mujoco.mj_kinematics(robot_model, data)
        np.testing.assert_allclose(data.site(TCP_SITE).xpos, T[i, :3, 3].numpy(), atol=1e-6)
        np.testing.assert_allclose(data.site(TCP_SITE).xmat.reshape(3, 3), T[i, :3, :3].numpy(), atol=1e-6)


def test_solutions_spread_over_the_redundancy() -> None:
    q, valid = ik(fk(torch.from_numpy(np.array(HOME))))
    assert valid.shape == (12,) and bool(valid.all())
    assert q[:, 6].max() - q[:, 6].min() > 2.0  # q7 spans a wide range
    # The first pick is the solution nearest HOME, and HOME itself is a solution of its own pose.
    assert (q[0] - torch.from_numpy(np.array(HOME))).abs().max() < 0.1


def test_closed_form_contains_the_true_configuration(rng: np.random.Generator) -> None:
    q_true = _random_q(rng, 50)
    g = ik_module.model_geometry()
    T7 = fk(q_true) @ torch.from_numpy(np.linalg.inv(g.T_link7_tcp))
    cand, pose = ik_module.analytic_candidates(T7[:, :3, :3], T7[:, :3, 3], q_true[:, 6:7], g)
    for i in range(50):
        err = (cand[pose == i] - q_true[i]).abs().amax(-1)
        assert err.numel() > 0 and err.min() < 1e-8


def test_unreachable_pose_gives_all_invalid(rng: np.random.Generator) -> None:
    T = fk(_random_q(rng, 3))
    T[1, :3, 3] = torch.tensor([2.0, 0.0, 0.5])  # 2 m away
    q, valid = ik(T)
    assert not bool(valid[1].any()) and bool(valid[0].any()) and bool(valid[2].any())
    assert torch.isfinite(q).all()
    q, valid = ik(T[1])
    assert q.shape == (12, 7) and not bool(valid.any())


def test_float32_and_batch_shapes(rng: np.random.Generator) -> None:
    T = fk(_random_q(rng, 6)).reshape(2, 3, 4, 4)
    q, valid = ik(T.float(), num=5)
    assert q.shape == (2, 3, 5, 7) and valid.shape == (2, 3, 5) and q.dtype == torch.float32
    assert bool(valid.any(-1).all())
    T_fk = fk(q.double())
    err = (T_fk[..., :3, 3] - T[..., None, :3, 3]).norm(dim=-1)
    assert err[valid].max() < 1e-3
    q_empty, valid_empty = ik(T[:0])
    assert q_empty.shape == (0, 3, 12, 7) and valid_empty.shape == (0, 3, 12)


def test_limit_margin_is_respected(rng: np.random.Generator) -> None:
    q, valid = ik(fk(_random_q(rng, 50)), config=IKConfig(limit_margin=0.2))
    q_min, q_max = torch.tensor(LIMITS.q_min + 0.2), torch.tensor(LIMITS.q_max - 0.2)
    assert bool(valid.any()) and bool(((q >= q_min) & (q <= q_max)).all(-1)[valid].all())


def test_bad_poses_name_the_index(rng: np.random.Generator) -> None:
    T = fk(_random_q(rng, 6)).reshape(2, 3, 4, 4)
    bad = T.clone()
    bad[1, 0, 0, 3] = math.nan
    with pytest.raises(InputError, match="pose 3 "):
        ik(bad)
    bad = T.clone()
    bad[0, 2, :3, :3] *= 1.01  # not orthonormal
    with pytest.raises(InputError, match=r"pose 2 .*orthonormal"):
        ik(bad)
    bad = T.clone()
    bad[1, 1, :3, 0] *= -1.0  # a reflection
    with pytest.raises(InputError, match="pose 4 "):
        ik(bad)
    bad = T.clone()
    bad[0, 1, 3, 0] = 0.5
    with pytest.raises(InputError, match=r"pose 1 .*bottom row"):
        ik(bad)
    with pytest.raises(InputError, match="shape"):
        ik(T[..., :3, :])
    with pytest.raises(InputError, match="num"):
        ik(T, num=0)
    with pytest.raises(ConfigError):
        IKConfig(limit_margin=-0.1)
