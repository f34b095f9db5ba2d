"""The PyTorch kinematics agree with MuJoCo's own kinematics on the same model, and with autograd."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
import torch

from datafarm.errors import AssetError, InputError
from datafarm.robot import LIMITS, LINK_BODIES, TCP_SITE, fk, fk_links, jacobian
from datafarm.robot.ik import panda_geometry
from datafarm.robot.kinematics import chain_arrays, chain_from_model
from datafarm.robot.model import arm_dof_indices, arm_qpos_indices


def _random_q(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform(LIMITS.q_min, LIMITS.q_max, size=(n, 7))


def _rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Angle (rad) of R_a^T R_b for (..., 3, 3) rotations, accurate near zero."""
    chord = np.linalg.norm(R_a - R_b, axis=(-2, -1)) / (2.0 * math.sqrt(2.0))
    return 2.0 * np.arcsin(np.clip(chord, 0.0, 1.0))


def _mujoco_frames(model: mujoco.MjModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TCP poses (n, 4, 4), LINK_BODIES frames (n, 9, 4, 4) and site Jacobians (n, 6, 7) from MuJoCo."""
    data = mujoco.MjData(model)
    qadr, dadr, site = arm_qpos_indices(model), arm_dof_indices(model), model.site(TCP_SITE).id
    bodies = [model.body(name).id for name in LINK_BODIES]
    T_tcp, T_links, J = np.tile(np.eye(4), (len(q), 1, 1)), np.tile(np.eye(4), (len(q), 9, 1, 1)), []
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for i, q_i in enumerate(q):
        data.qpos[qadr] = q_i
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        T_tcp[i, :3, :3], T_tcp[i, :3, 3] = data.site_xmat[site].reshape(3, 3), data.site_xpos[site]
        T_links[i, :, :3, :3] = data.xmat[bodies].reshape(-1, 3, 3)
        T_links[i, :, :3, 3] = data.xpos[bodies]
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        J.append(np.vstack([jacp[:, dadr], jacr[:, dadr]]))
    return T_tcp, T_links, np.stack(J)


def test_fk_and_link_frames_match_mujoco(robot_model: mujoco.MjModel, rng: np.random.Generator) -> None:
    q = _random_q(rng, 1000)
    T_mj, T_links_mj, _ = _mujoco_frames(robot_model, q)
    T = fk(torch.from_numpy(q)).numpy()
    T_links = fk_links(torch.from_numpy(q)).numpy()
    assert T.shape == (1000, 4, 4) and T_links.shape == (1000, len(LINK_BODIES), 4, 4)
    assert np.abs(T[:, :3, 3] - T_mj[:, :3, 3]).max() < 1e-5
    assert _rotation_angle(T[:, :3, :3], T_mj[:, :3, :3]).max() < 1e-5
    np.testing.assert_allclose(T[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (1000, 1)))
    assert np.abs(T_links[..., :3, 3] - T_links_mj[..., :3, 3]).max() < 1e-5
    assert _rotation_angle(T_links[..., :3, :3], T_links_mj[..., :3, :3]).max() < 1e-5


def test_jacobian_matches_mj_jac_site(robot_model: mujoco.MjModel, rng: np.random.Generator) -> None:
    q = _random_q(rng, 200)
    _, _, J_mj = _mujoco_frames(robot_model, q)
    J = jacobian(torch.from_numpy(q)).numpy()
    assert J.shape == (200, 6, 7)
    np.testing.assert_allclose(J, J_mj, atol=1e-9)


def test_jacobian_matches_autograd(rng: np.random.Generator) -> None:
    q = torch.from_numpy(_random_q(rng, 5))
    for q_i in q:
        dT = torch.autograd.functional.jacobian(fk, q_i)  # (4, 4, 7)
        R = fk(q_i)[:3, :3]
        J_lin = dT[:3, 3, :]
        # dR/dq_k R^T is the cross-product matrix of the k-th angular velocity column.
        W = torch.einsum("abk,cb->kac", dT[:3, :3, :], R)  # (7, 3, 3)
        J_ang = torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]])  # (3, 7)
        torch.testing.assert_close(jacobian(q_i), torch.cat([J_lin, J_ang]), atol=1e-10, rtol=0)


def test_gradcheck_fk_float64(rng: np.random.Generator) -> None:
    q = torch.from_numpy(_random_q(rng, 3)).requires_grad_(True)
    assert torch.autograd.gradcheck(fk, (q,))
    assert torch.autograd.gradcheck(lambda x: fk_links(x)[..., 4, :3, :], (q,))


def test_float32_follows_dtype_and_agrees(rng: np.random.Generator) -> None:
    q64 = torch.from_numpy(_random_q(rng, 256))
    q32 = q64.float()
    for fn in (fk, fk_links, jacobian):
        out32, out64 = fn(q32), fn(q64)
        assert out32.dtype == torch.float32 and out64.dtype == torch.float64
        assert (out32.double() - out64).abs().max() < 1e-5


def test_leading_batch_dims(rng: np.random.Generator) -> None:
    q = torch.from_numpy(_random_q(rng, 6)).reshape(2, 3, 7)
    assert fk(q).shape == (2, 3, 4, 4)
    assert fk_links(q).shape == (2, 3, 9, 4, 4)
    assert jacobian(q).shape == (2, 3, 6, 7)
    torch.testing.assert_close(fk(q[1, 2]), fk(q)[1, 2])
    assert fk(q[:0]).shape == (0, 3, 4, 4)
    torch.testing.assert_close(fk_links(q)[..., 0, :, :], torch.eye(4, dtype=q.dtype).expand(2, 3, 4, 4))


def test_bad_joint_arrays_name_the_index() -> None:
    q = torch.zeros(4, 3, 7, dtype=torch.float64)
    q[2, 1, 5] = math.nan
    with pytest.raises(InputError, match=r"configuration 7 .*joint 6"):
        fk(q)
    q[2, 1, 5] = math.inf
    with pytest.raises(InputError, match="configuration 7"):
        jacobian(q)
    with pytest.raises(InputError, match="shape"):
        fk_links(torch.zeros(3, 6))
    with pytest.raises(InputError, match="float"):
        fk(torch.zeros(3, 7, dtype=torch.int64))
    with pytest.raises(InputError, match="Tensor"):
        fk(np.zeros(7))  # type: ignore[arg-type]


def test_chain_is_read_from_the_model(robot_model: mujoco.MjModel) -> None:
    """A different model gives a different chain (no hard-coded table); a non-Panda one is refused by IK."""
    chain = chain_arrays()
    np.testing.assert_allclose(chain_from_model(robot_model).T_fixed, chain.T_fixed)
    # Link7 -> TCP: 0.107 (flange) + 0.0038 (2F-85 mount) + 0.13 (pads) along z, then -45 deg about z.
    T_link7_tcp = chain.T_link7_gripper @ chain.T_gripper_tcp
    np.testing.assert_allclose(T_link7_tcp[:3, 3], [0.0, 0.0, 0.2408], atol=1e-9)
    angle = math.atan2(T_link7_tcp[1, 0], T_link7_tcp[0, 0])
    assert angle == pytest.approx(-math.pi / 4)
    assert panda_geometry(chain).d1 == pytest.approx(0.333)
    T_fixed = chain.T_fixed.copy()
    T_fixed[3, 1, 3] = 0.05  # link4 moved sideways
    bent = dataclasses.replace(chain, T_fixed=T_fixed)
    with pytest.raises(AssetError, match="joint4"):
        panda_geometry(bent)
