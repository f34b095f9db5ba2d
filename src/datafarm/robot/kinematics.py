"""Forward kinematics and the geometric Jacobian of the Panda + 2F-85 in PyTorch.

Everything is read from the MuJoCo model (`datafarm.robot.mj_model()`): each body's
`body_pos` / `body_quat`, each arm joint's axis and anchor, and the TCP site's pos/quat.
There is no hand-typed DH table; the MJCF is the single source of truth. The chain is
extracted once, and its constants are cached per (dtype, device).

Frames: every pose is relative to the robot base body `link0` (which is the world frame of
our scene). A body frame here is what MuJoCo reports as `xpos` / `xmat` for that body.

All functions are batched over any leading dimensions, differentiable with autograd, and
follow the dtype (float32 / float64) and device of `q`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from torch import Tensor

from datafarm.errors import AssetError, InputError
from datafarm.robot.model import ARM_JOINTS, BASE_BODY, GRIPPER_BODY, TCP_SITE, mj_model

NUM_JOINTS = len(ARM_JOINTS)
# The bodies whose frames `fk_links` returns, in order. "base" is the 2F-85 gripper base,
# rigidly attached to link7 (through the bodies `attachment` and `base_mount`).
LINK_BODIES: tuple[str, ...] = (BASE_BODY, *(f"link{i}" for i in range(1, 8)), GRIPPER_BODY)


@dataclass(frozen=True)
class ChainArrays:
    """The kinematic chain link0 -> link7 -> gripper base -> TCP, as float64 numpy arrays.

    For joint k (k = 0..6) the body frame of link(k+1) relative to the body frame before it is
    `T_fixed[k] @ Trans(anchor[k]) @ Rot(axis[k], q[k]) @ Trans(-anchor[k])`.

    T_fixed: (7, 4, 4), fixed transform from the previous link frame to link(k+1) before its joint.
    axis: (7, 3) unit joint axes in the link frame. anchor: (7, 3) joint anchors in the link frame.
    T_link7_gripper: (4, 4) link7 -> gripper base. T_gripper_tcp: (4, 4) gripper base -> TCP site.
    """

    T_fixed: np.ndarray
    axis: np.ndarray
    anchor: np.ndarray
    T_link7_gripper: np.ndarray
    T_gripper_tcp: np.ndarray


def _pose_matrix(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Homogeneous (4, 4) transform from a position (3,) and a w-x-y-z quaternion (4,)."""
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=np.float64))
    T = np.eye(4)
    T[:3, :3] = R.reshape(3, 3)
    T[:3, 3] = pos
    return T


def _body_path(model: mujoco.MjModel, root: str, leaf: str) -> list[int]:
    """Body ids from just below `root` down to `leaf` (inclusive), following parent links."""
    root_id, body = model.body(root).id, model.body(leaf).id
    path: list[int] = []
    while body != root_id:
        if body == 0:
            raise AssetError(f"body {leaf!r} is not below {root!r} in the robot model")
        path.append(body)
        body = int(model.body_parentid[body])
    return path[::-1]


def chain_from_model(model: mujoco.MjModel) -> ChainArrays:
    """Read the arm's chain (link0 -> gripper base -> TCP) out of a compiled MuJoCo model."""
    T_fixed: list[np.ndarray] = []
    axes: list[np.ndarray] = []
    anchors: list[np.ndarray] = []
    T_acc = np.eye(4)  # fixed transform accumulated since the last joint
    for body in _body_path(model, BASE_BODY, GRIPPER_BODY):
        T_acc = T_acc @ _pose_matrix(model.body_pos[body], model.body_quat[body])
        if model.body_jntnum[body] == 0:
            continue
        joint = int(model.body_jntadr[body])
        k = len(axes)
        if k >= NUM_JOINTS or model.body_jntnum[body] != 1 or model.joint(joint).name != ARM_JOINTS[k]:
            raise AssetError(f"body {model.body(body).name!r}: expected one joint, arm joint {k + 1} of 7")
        if model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_HINGE:
            raise AssetError(f"joint {ARM_JOINTS[k]!r} is not a hinge")
        T_fixed.append(T_acc)
        axes.append(model.jnt_axis[joint] / np.linalg.norm(model.jnt_axis[joint]))
        anchors.append(model.jnt_pos[joint].copy())
        T_acc = np.eye(4)
    if len(axes) != NUM_JOINTS:
        raise AssetError(f"expected {NUM_JOINTS} arm joints between {BASE_BODY!r} and {GRIPPER_BODY!r}")
    site = model.site(TCP_SITE)
    if int(site.bodyid[0]) != model.body(GRIPPER_BODY).id:
        raise AssetError(f"site {TCP_SITE!r} must hang off body {GRIPPER_BODY!r}")
    return ChainArrays(
        T_fixed=np.stack(T_fixed),
        axis=np.stack(axes),
        anchor=np.stack(anchors),
        T_link7_gripper=T_acc,
        T_gripper_tcp=_pose_matrix(site.pos, site.quat),
    )


@functools.lru_cache(maxsize=1)
def chain_arrays() -> ChainArrays:
    """The chain of `datafarm.robot.mj_model()`, extracted once per process (read-only arrays)."""
    chain = chain_from_model(mj_model())
    for array in (chain.T_fixed, chain.axis, chain.anchor, chain.T_link7_gripper, chain.T_gripper_tcp):
        array.setflags(write=False)
    return chain


@dataclass(frozen=True)
class _ChainTensors:
    """Per-joint constants so that the local transform of joint k at angle q is

        [R_local | p_local] = [1, sin(q), 1 - cos(q)] @ [C_R[k] | C_p[k]]

    (Rodrigues' formula folded into the fixed transform, so that one batched matmul builds all
    seven local transforms). Shapes: C_R: (7, 3, 9) (rows of flattened 3x3), C_p: (7, 3, 3).
    """

    C_R: Tensor
    C_p: Tensor
    axis: Tensor  # (7, 3)
    anchor: Tensor  # (7, 3)
    R_link7_gripper: Tensor  # (3, 3)
    p_link7_gripper: Tensor  # (3,)
    R_gripper_tcp: Tensor  # (3, 3)
    p_gripper_tcp: Tensor  # (3,)


def _skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices of vectors (..., 3) -> (..., 3, 3)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(*v.shape[:-1], 3, 3)


@functools.lru_cache(maxsize=16)
def chain_tensors(dtype: torch.dtype, device: torch.device) -> _ChainTensors:
    """The chain's constants as tensors of `dtype` on `device` (cached)."""
    c = chain_arrays()
    R_fix, p_fix = c.T_fixed[:, :3, :3], c.T_fixed[:, :3, 3]
    K = _skew(c.axis)  # (7, 3, 3)
    A = np.stack([R_fix, R_fix @ K, R_fix @ K @ K], axis=1)  # (7, 3, 3, 3): coefficient of 1, sin, 1 - cos
    # p_local = p_fix + R_fix anchor - R_fix Rot(q) anchor
    b = np.zeros((NUM_JOINTS, 3, 3))
    b[:, 0] = p_fix  # the R_fix anchor terms of the constant part cancel
    b[:, 1:] = -(A[:, 1:] @ c.anchor[:, None, :, None])[..., 0]

    def t(x: np.ndarray) -> Tensor:
        return torch.tensor(np.array(x), dtype=dtype, device=device)

    return _ChainTensors(
        C_R=t(A.reshape(NUM_JOINTS, 3, 9)),
        C_p=t(b),
        axis=t(c.axis),
        anchor=t(c.anchor),
        R_link7_gripper=t(c.T_link7_gripper[:3, :3]),
        p_link7_gripper=t(c.T_link7_gripper[:3, 3]),
        R_gripper_tcp=t(c.T_gripper_tcp[:3, :3]),
        p_gripper_tcp=t(c.T_gripper_tcp[:3, 3]),
    )


def check_joint_array(q: Tensor, name: str = "q") -> Tensor:
    """Validate a joint array (..., 7): a floating tensor with finite values; returns it.

    Raises InputError naming the first offending configuration by its flat index over the
    leading dimensions.
    """
    if not isinstance(q, Tensor):
        raise InputError(f"{name}: expected a torch.Tensor of shape (..., 7), got {type(q).__name__}")
    if q.ndim < 1 or q.shape[-1] != NUM_JOINTS:
        raise InputError(f"{name}: expected shape (..., {NUM_JOINTS}), got {tuple(q.shape)}")
    if not q.is_floating_point():
        raise InputError(f"{name}: expected a float32/float64 tensor, got {q.dtype}")
    finite = torch.isfinite(q.detach()).reshape(-1, NUM_JOINTS)
    if not bool(finite.all()):
        flat, joint = (~finite).nonzero()[0].tolist()
        raise InputError(
            f"{name}: configuration {flat} (flat index over the leading dimensions) has a non-finite "
            f"value at joint {joint + 1}: {q.detach().reshape(-1, NUM_JOINTS)[flat].tolist()}"
        )
    return q


def _matvec(R: Tensor, v: Tensor) -> Tensor:
    """R @ v for R: (..., 3, 3), v: (..., 3) -> (..., 3)."""
    return (R @ v[..., None])[..., 0]


def _link_frames(q: Tensor) -> tuple[list[Tensor], list[Tensor]]:
    """Frames of link1..link7 and the gripper base for q (M, 7): 8 rotations (M, 3, 3), 8 positions (M, 3)."""
    ch = chain_tensors(q.dtype, q.device)
    q_jm = q.T  # (7, M), joint-major so that each joint's local transforms are contiguous
    coef = torch.stack([torch.ones_like(q_jm), torch.sin(q_jm), 1.0 - torch.cos(q_jm)], dim=-1)  # (7, M, 3)
    R_loc = (coef @ ch.C_R).reshape(NUM_JOINTS, -1, 3, 3)  # (7, M, 3, 3)
    p_loc = coef @ ch.C_p  # (7, M, 3)
    R, p = R_loc[0], p_loc[0]
    Rs, ps = [R], [p]
    for k in range(1, NUM_JOINTS):
        R, p = R @ R_loc[k], p + _matvec(R, p_loc[k])
        Rs.append(R)
        ps.append(p)
    Rs.append(R @ ch.R_link7_gripper)
    ps.append(p + _matvec(R, ch.p_link7_gripper))
    return Rs, ps


def _homogeneous(R: Tensor, p: Tensor) -> Tensor:
    """(..., 3, 3) and (..., 3) -> (..., 4, 4)."""
    bottom = torch.zeros((*R.shape[:-2], 1, 4), dtype=R.dtype, device=R.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([torch.cat([R, p[..., None]], dim=-1), bottom], dim=-2)


def _tcp_from_gripper(R_g: Tensor, p_g: Tensor) -> tuple[Tensor, Tensor]:
    ch = chain_tensors(R_g.dtype, R_g.device)
    return R_g @ ch.R_gripper_tcp, p_g + _matvec(R_g, ch.p_gripper_tcp)


def fk_tcp_rp(q: Tensor) -> tuple[Tensor, Tensor]:
    """TCP rotation (..., 3, 3) and position (..., 3) in the base frame; no input checks (internal)."""
    Rs, ps = _link_frames(q.reshape(-1, NUM_JOINTS))
    R, p = _tcp_from_gripper(Rs[-1], ps[-1])
    return R.reshape(*q.shape[:-1], 3, 3), p.reshape(*q.shape[:-1], 3)


def fk(q: Tensor) -> Tensor:
    """Pose of the TCP site in the base frame: q (..., 7) -> T_base_tcp (..., 4, 4)."""
    R, p = fk_tcp_rp(check_joint_array(q))
    return _homogeneous(R, p)


def fk_links(q: Tensor) -> Tensor:
    """Body frames of LINK_BODIES in the base frame: q (..., 7) -> T_base_link (..., 9, 4, 4).

    Index 0 is link0 itself (the identity), 1..7 are link1..link7, 8 is the gripper base;
    these are the frames MuJoCo reports as `xpos` / `xmat` (relative to link0).
    """
    Rs, ps = _link_frames(check_joint_array(q).reshape(-1, NUM_JOINTS))
    T = _homogeneous(torch.stack(Rs, dim=1), torch.stack(ps, dim=1))  # (M, 8, 4, 4)
    eye = torch.eye(4, dtype=q.dtype, device=q.device).expand(T.shape[0], 1, 4, 4)
    return torch.cat([eye, T], dim=1).reshape(*q.shape[:-1], len(LINK_BODIES), 4, 4)


def jacobian(q: Tensor) -> Tensor:
    """Geometric Jacobian of the TCP in the base frame: q (..., 7) -> J (..., 6, 7).

    Rows 0-2 map joint velocities to the TCP's linear velocity, rows 3-5 to its angular
    velocity (both in the base frame), as `mujoco.mj_jacSite` does.
    """
    Rs, ps = _link_frames(check_joint_array(q).reshape(-1, NUM_JOINTS))
    ch = chain_tensors(q.dtype, q.device)
    R_j, p_j = (
        torch.stack(Rs[:NUM_JOINTS], dim=1),
        torch.stack(ps[:NUM_JOINTS], dim=1),
    )  # (M, 7, 3, 3), (M, 7, 3)
    axis_base = _matvec(R_j, ch.axis)  # (M, 7, 3)
    anchor_base = p_j + _matvec(R_j, ch.anchor)  # (M, 7, 3)
    _, p_tcp = _tcp_from_gripper(Rs[-1], ps[-1])  # (M, 3)
    J_lin = torch.linalg.cross(axis_base, p_tcp[:, None, :] - anchor_base, dim=-1)  # (M, 7, 3)
    J = torch.cat([J_lin, axis_base], dim=-1).transpose(-1, -2)  # (M, 6, 7)
    return J.reshape(*q.shape[:-1], 6, NUM_JOINTS)
