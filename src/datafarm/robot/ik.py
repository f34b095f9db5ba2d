"""Batched inverse kinematics of the Panda + 2F-85 that enumerates arm postures.

For a TCP pose the Panda has a one-dimensional family of solutions (it is redundant). We
parameterise that family by joint 7, as He & Liu's analytic solver does: for a fixed q7 the
remaining six joints follow in closed form, with up to 8 branches (elbow q4 +-, the arm plane's
two orientations, shoulder flip). We evaluate this on a grid of q7 values for every pose at
once, keep the in-limit branches, pick `num` of them that are far apart in joint space
(farthest-point selection), and check each pick with our own FK (`kinematics.fk`).

Why hand-written instead of the registry package `frankik` (which implements He & Liu): it is
not batched; it solves one pose and one q7 per call from Python (a few hundred poses/s with 32
q7 samples, see bench/bench_kinematics.py), while the planner needs thousands of poses per
second, on a CPU or a GPU. The solver below is written in torch and vectorised over poses x q7
samples x branches; it reads its geometry from our MuJoCo model (not from Franka's DH table)
and targets our TCP (2F-85 pads), not the Franka hand.

Derivation (all vectors in the base frame link0):
- link7's frame B7 = T_base_tcp @ inv(T_link7_tcp). For a given q7, link6's frame follows:
  the wrist centre W (origin of link5 = link6) and its axes x6, y6, z6.
- The shoulder S (origin of link1/link2, on the axes of joints 1-3) is fixed. |W - S| depends
  only on q4 (law of cosines through the elbow offsets): two candidate q4.
- S, the elbow and W lie in one plane (the arm plane) whose normal is y3 = -z4; it may rotate
  about the line SW by an angle psi. Joint 5's axis z5 = y4 lies in that plane at a fixed angle
  to SW, and must be perpendicular to joint 6's axis z6: sin(psi) = alpha (U.z6) / (beta |g|),
  two solutions.
- That fixes link3's rotation R3 = Rz(q1) Ry(q2) Rz(q3) (ZYZ Euler; two shoulder branches),
  and R4^T R6 = Ry(q5) Rz(q6) gives q5, q6.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from datafarm.errors import AssetError, ConfigError, InputError
from datafarm.robot.kinematics import NUM_JOINTS, ChainArrays, chain_arrays, fk_tcp_rp
from datafarm.robot.limits import HOME, LIMITS

BRANCHES = 8  # q4 (2) x arm plane (2) x shoulder (2) per q7 sample


@dataclass(frozen=True)
class IKConfig:
    """Settings of `ik`. Defaults: the paper's FK check (5 mm / 0.05 rad).

    num_q7: q7 samples of the first, uniform grid over joint 7's range.
    refine_q7: q7 samples of the second grid, over the q7 span that gave valid solutions, for
        poses that got fewer than `num` distinct solutions from the first grid (0: no refinement).
    distinct_tol: two solutions are distinct if some joint differs by more than this (rad).
    pos_tol, rot_tol: FK check of every returned solution (m, rad).
    limit_margin: solutions stay this far inside the joint limits (rad).
    max_candidates: at most this many valid candidates per pose enter the selection (an evenly
        strided subset over q7 of the rest; bounds the selection's cost).
    chunk_size: poses solved at once (bounds memory: ~ chunk_size x num_q7 x 8 candidates).
    """

    num_q7: int = 64
    refine_q7: int = 32
    distinct_tol: float = 0.1
    pos_tol: float = 0.005
    rot_tol: float = 0.05
    limit_margin: float = 0.0
    max_candidates: int = 96
    chunk_size: int = 1024

    def __post_init__(self) -> None:
        if min(self.num_q7, self.chunk_size, self.max_candidates) < 1 or self.refine_q7 < 0:
            raise ConfigError("IKConfig: num_q7, max_candidates and chunk_size must be >= 1, refine_q7 >= 0")
        if self.distinct_tol < 0 or self.pos_tol <= 0 or self.rot_tol <= 0:
            raise ConfigError("IKConfig: distinct_tol must be >= 0, pos_tol and rot_tol > 0")
        if not 0 <= self.limit_margin < 0.5:
            raise ConfigError(f"IKConfig: limit_margin must be in [0, 0.5) rad, got {self.limit_margin}")


@dataclass(frozen=True)
class PandaGeometry:
    """The lengths the analytic solver needs, read from the MuJoCo chain (metres).

    d1: base -> shoulder height; d3: shoulder -> link3 along -y2; a4: link3 -> link4 along x3;
    p5: link4 -> link5 origin (x, y) in link4's frame; a7: link6 -> link7 along x6;
    T_link7_tcp: (4, 4) link7 -> TCP (through the 2F-85 base).
    """

    d1: float
    d3: float
    a4: float
    p5: tuple[float, float]
    a7: float
    T_link7_tcp: np.ndarray


# Fixed rotations about x (degrees) between consecutive Panda links; the solver's derivation
# relies on this pattern, so the model is checked against it rather than trusted blindly.
_PANDA_RX_DEG = (0.0, -90.0, 90.0, 90.0, -90.0, 90.0, 90.0)


def _rx(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def panda_geometry(chain: ChainArrays) -> PandaGeometry:
    """Read the Panda's lengths from `chain`; AssetError if the chain is not Panda-shaped."""
    p = chain.T_fixed[:, :3, 3]  # (7, 3)
    geom = PandaGeometry(
        d1=float(p[0, 2]),
        d3=float(-p[2, 1]),
        a4=float(p[3, 0]),
        p5=(float(p[4, 0]), float(p[4, 1])),
        a7=float(p[6, 0]),
        T_link7_tcp=chain.T_link7_gripper @ chain.T_gripper_tcp,
    )
    expected_p = np.zeros((NUM_JOINTS, 3))
    expected_p[0, 2], expected_p[2, 1], expected_p[3, 0] = geom.d1, -geom.d3, geom.a4
    expected_p[4, :2], expected_p[6, 0] = geom.p5, geom.a7
    for k in range(NUM_JOINTS):
        R_ok = np.allclose(chain.T_fixed[k, :3, :3], _rx(_PANDA_RX_DEG[k]), atol=1e-9)
        p_ok = np.allclose(p[k], expected_p[k], atol=1e-9)
        axis_ok = np.allclose(chain.axis[k], [0.0, 0.0, 1.0]) and np.allclose(chain.anchor[k], 0.0)
        if not (R_ok and p_ok and axis_ok):
            raise AssetError(f"IK: joint{k + 1} of the robot model does not have the Panda's geometry")
    return geom


@functools.lru_cache(maxsize=1)
def model_geometry() -> PandaGeometry:
    """`panda_geometry` of `datafarm.robot.mj_model()` (cached)."""
    return panda_geometry(chain_arrays())


def _first_bad(bad: Tensor) -> int:
    """Flat index of the first True in a (M,) bool tensor."""
    return int(bad.nonzero()[0, 0])


def check_pose_array(T: Tensor, name: str = "T_base_tcp", tol: float = 1e-4) -> Tensor:
    """Validate poses (..., 4, 4): finite, bottom row (0, 0, 0, 1), rotation orthonormal with det +1.

    Raises InputError naming the first offending pose by its flat index over the leading dims.
    """
    if not isinstance(T, Tensor):
        raise InputError(f"{name}: expected a torch.Tensor of shape (..., 4, 4), got {type(T).__name__}")
    if T.ndim < 2 or tuple(T.shape[-2:]) != (4, 4):
        raise InputError(f"{name}: expected shape (..., 4, 4), got {tuple(T.shape)}")
    if not T.is_floating_point():
        raise InputError(f"{name}: expected a float32/float64 tensor, got {T.dtype}")
    flat = T.detach().reshape(-1, 4, 4)
    bad = ~torch.isfinite(flat).reshape(-1, 16).all(-1)
    if bool(bad.any()):
        raise InputError(f"{name}: pose {_first_bad(bad)} (flat index) has a non-finite entry")
    bottom = flat.new_tensor([0.0, 0.0, 0.0, 1.0])
    bad = (flat[:, 3] - bottom).abs().amax(-1) > tol
    if bool(bad.any()):
        raise InputError(
            f"{name}: pose {_first_bad(bad)} (flat index) has a bottom row other than (0, 0, 0, 1)"
        )
    R = flat[:, :3, :3]
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    bad = ((R.transpose(-1, -2) @ R - eye).abs().amax((-1, -2)) > tol) | (torch.linalg.det(R) <= 0)
    if bool(bad.any()):
        i = _first_bad(bad)
        raise InputError(f"{name}: pose {i} (flat index) has a rotation that is not orthonormal with det +1")
    return T


def _dot(a: Tensor, b: Tensor) -> Tensor:
    return (a * b).sum(-1, keepdim=True)


def _unit(v: Tensor) -> Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def _wrist(R7: Tensor, p7: Tensor, q7: Tensor, g: PandaGeometry) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Wrist centre W and link6's axes for link7 poses R7 (N, 3, 3), p7 (N, 3) and q7 (N, Q).

    Returns W, x6, y6, z6, each (N, Q, 3): link6 = link7 @ Rz(-q7) @ Rx(-90) @ Trans(-a7, 0, 0).
    """
    x7, y7, z7 = R7[:, None, :, 0], R7[:, None, :, 1], R7[:, None, :, 2]  # (N, 1, 3)
    c7, s7 = torch.cos(q7)[..., None], torch.sin(q7)[..., None]  # (N, Q, 1)
    x6 = c7 * x7 - s7 * y7
    z6 = s7 * x7 + c7 * y7
    W = p7[:, None, :] - g.a7 * x6
    return W, x6, (-z7).expand_as(x6), z6


def _elbow(W: Tensor, g: PandaGeometry) -> tuple[Tensor, Tensor]:
    """The two q4 (N, Q, 2) that put the wrist at distance |W - S| from the shoulder, and reach (N, Q, 1).

    With link5's origin p5 in link4 and link4's origin (a4, 0, 0) in link3, where the shoulder is
    (0, 0, -d3): |W - S|^2 = K + A cos(q4) + B sin(q4).
    """
    px, py = g.p5
    A = 2.0 * (g.a4 * px + g.d3 * py)
    B = 2.0 * (g.d3 * px - g.a4 * py)
    K = g.a4**2 + g.d3**2 + px**2 + py**2
    D = W.clone()
    D[..., 2] -= g.d1
    ratio = ((D * D).sum(-1, keepdim=True) - K) / math.hypot(A, B)  # (N, Q, 1)
    reach = ratio.abs() <= 1.0
    spread = torch.acos(ratio.clamp(-1.0, 1.0))
    phi = math.atan2(B, A)
    return torch.cat([phi + spread, phi - spread], dim=-1), reach


def _arm_plane(W: Tensor, z6: Tensor, q4: Tensor, g: PandaGeometry) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Columns r0, r1, r2 (M, 2, 3) of link3's rotation R3 for both arm-plane solutions, and ok (M, 2).

    W, z6: (M, 3) wrist centre and joint 6's axis; q4: (M,). In link3's x-z plane the wrist
    sits at (wx, wz) from the shoulder and z5 = (-sin q4, 0, cos q4); in the base frame
    z5 = alpha U + beta (U x N) with U the unit shoulder -> wrist vector and N the plane normal.
    """
    px, py = g.p5
    c4, s4 = torch.cos(q4)[:, None], torch.sin(q4)[:, None]  # (M, 1)
    wx = g.a4 + px * c4 - py * s4
    wz = g.d3 + px * s4 + py * c4
    Lg = torch.sqrt(wx * wx + wz * wz)
    alpha, beta = (c4 * wz - s4 * wx) / Lg, (s4 * wz + c4 * wx) / Lg
    D = W.clone()
    D[:, 2] -= g.d1
    U = _unit(D)
    uz = _dot(U, z6)
    gvec = z6 - uz * U  # part of z6 across U
    gn = gvec.norm(dim=-1, keepdim=True)
    g_hat = gvec / gn.clamp_min(1e-12)
    h = torch.linalg.cross(U, g_hat, dim=-1)
    denom = beta * gn
    sin_psi = alpha * uz / torch.where(denom.abs() > 1e-12, denom, torch.full_like(denom, 1e-12))  # (M, 1)
    ok = (sin_psi.abs() <= 1.0).expand(-1, 2)
    sin_psi = sin_psi.clamp(-1.0, 1.0)
    cos_psi = torch.sqrt(1.0 - sin_psi * sin_psi) * sin_psi.new_tensor([1.0, -1.0])  # (M, 2)
    sin_psi, cos_psi = sin_psi[..., None], cos_psi[..., None]  # (M, 1, 1), (M, 2, 1)
    U, g_hat, h = U[:, None], g_hat[:, None], h[:, None]  # (M, 1, 3)
    Nrm = cos_psi * g_hat + sin_psi * h  # arm plane normal = y3
    Wd = cos_psi * h - sin_psi * g_hat  # U x Nrm
    wx, wz, Lg = wx[..., None], wz[..., None], Lg[..., None]
    return (U * wx - Wd * wz) / Lg, Nrm, (U * wz + Wd * wx) / Lg, ok


def _wrist_joints(
    r0: Tensor, r2: Tensor, Nrm: Tensor, q4: Tensor, x6: Tensor, y6: Tensor, z6: Tensor
) -> tuple[Tensor, Tensor]:
    """q5, q6 (M, 2) from R4^T R6 = Ry(q5) Rz(q6), with R4 = R3 Rx(90) Rz(q4).

    r0, r2, Nrm: (M, 2, 3) columns of R3; q4: (M,); x6, y6, z6: (M, 3) link6's axes.
    """
    c4, s4 = torch.cos(q4)[:, None, None], torch.sin(q4)[:, None, None]  # (M, 1, 1)
    x4 = c4 * r0 + s4 * r2
    y4 = c4 * r2 - s4 * r0
    x6, y6, z6 = x6[:, None], y6[:, None], z6[:, None]
    q5 = torch.atan2(_dot(x4, z6), -_dot(Nrm, z6))[..., 0]  # z4 = -Nrm
    q6 = torch.atan2(_dot(y4, x6), _dot(y4, y6))[..., 0]
    return q5, q6


def _shoulder(r0: Tensor, r1: Tensor, r2: Tensor) -> Tensor:
    """(q1, q2, q3) of both shoulder branches of R3 = Rz(q1) Ry(q2) Rz(q3): r* (..., 3) -> (..., 2, 3)."""
    sigma = r0.new_tensor([1.0, -1.0])  # sign of sin(q2)
    z3x, z3y, z3z = (r2[..., i, None] for i in range(3))  # (..., 1)
    q2 = sigma * torch.acos(z3z.clamp(-1.0, 1.0))
    q1 = torch.atan2(sigma * z3y, sigma * z3x)
    q3 = torch.atan2(sigma * r1[..., 2, None], -sigma * r0[..., 2, None])
    return torch.stack([q1, q2, q3], dim=-1)


def _wrap_joint(x: Tensor, joint: int, margin: float) -> tuple[Tensor, Tensor]:
    """Shift angles of `joint` (0-based) by 2 pi multiples to >= q_min + margin; also x <= q_max - margin."""
    lo, hi = LIMITS.q_min[joint] + margin, LIMITS.q_max[joint] - margin
    x = x - (2.0 * math.pi) * torch.floor((x - lo) * (0.5 / math.pi))
    return x, x <= hi


def analytic_candidates(
    R7: Tensor, p7: Tensor, q7: Tensor, g: PandaGeometry, margin: float = 0.0
) -> tuple[Tensor, Tensor]:
    """All valid closed-form solutions for link7 poses R7 (N, 3, 3), p7 (N, 3) at q7 samples (N, Q).

    Returns a ragged list: q (M, 7) and the pose index (M,) of each, in pose order. Valid means
    the elbow reaches, the arm plane exists and every joint (wrapped by 2 pi towards its range)
    is within its limits shrunk by `margin`. Branches are pruned stage by stage (q4, then the
    arm plane with q5, q6, then the shoulder), so later stages only see the survivors.
    """
    W, x6, y6, z6 = _wrist(R7, p7, q7, g)  # (N, Q, 3)
    q4, reach = _elbow(W, g)  # (N, Q, 2), (N, Q, 1)
    q4, ok4 = _wrap_joint(q4, 3, margin)
    q7, ok7 = _wrap_joint(q7, 6, margin)
    keep = reach & ok4 & ok7[..., None]  # (N, Q, 2)
    pose, sample, _ = keep.nonzero(as_tuple=True)  # (M1,), row-major like q4[keep]
    q4 = q4[keep]
    W, x6, y6, z6, q7 = (v[pose, sample] for v in (W, x6, y6, z6, q7))
    r0, r1, r2, plane_ok = _arm_plane(W, z6, q4, g)  # (M1, 2, 3), (M1, 2)
    q5, q6 = _wrist_joints(r0, r2, r1, q4, x6, y6, z6)  # (M1, 2)
    (q5, ok5), (q6, ok6) = _wrap_joint(q5, 4, margin), _wrap_joint(q6, 5, margin)
    row, psi = (plane_ok & ok5 & ok6).nonzero(as_tuple=True)  # (M2,)
    q123 = _shoulder(r0[row, psi], r1[row, psi], r2[row, psi])  # (M2, 2, 3)
    wrapped = [_wrap_joint(q123[..., j], j, margin) for j in range(3)]
    q123 = torch.stack([w[0] for w in wrapped], dim=-1)
    row2, shoulder = (wrapped[0][1] & wrapped[1][1] & wrapped[2][1]).nonzero(as_tuple=True)  # (M3,)
    first = row[row2]  # index into the M1 entries
    rest = torch.stack([q4[first], q5[first, psi[row2]], q6[first, psi[row2]], q7[first]], dim=-1)
    return torch.cat([q123[row2, shoulder], rest], dim=-1), pose[first]


def to_padded(q: Tensor, pose: Tensor, num_poses: int, max_width: int) -> tuple[Tensor, Tensor]:
    """Ragged candidates q (M, 7) with sorted pose indices (M,) -> padded (N, C, 7) and valid (N, C).

    C is the largest count of any pose, at most `max_width`: a pose with more candidates keeps
    an evenly strided subset of them (they are ordered by q7 sample, so the subset still covers
    its q7 span). Padding holds zeros and is marked invalid.
    """
    counts = torch.bincount(pose, minlength=num_poses)  # (N,)
    width = min(max(int(counts.max()), 1), max_width) if num_poses else 1
    rank = torch.arange(q.shape[0], device=q.device) - (torch.cumsum(counts, 0) - counts)[pose]
    count = counts[pose]
    # With count c > width, candidate r is kept when a multiple of c / width falls in (r, r + 1].
    slot = torch.where(count > width, ((rank + 1) * width) // count - 1, rank)
    keep = (count <= width) | (((rank + 1) * width) // count > (rank * width) // count)
    padded = q.new_zeros((num_poses, width, q.shape[-1]))
    valid = torch.zeros((num_poses, width), dtype=torch.bool, device=q.device)
    padded[pose[keep], slot[keep]] = q[keep]
    valid[pose[keep], slot[keep]] = True
    return padded, valid


def q7_grid(lo: Tensor, hi: Tensor, num: int) -> Tensor:
    """`num` evenly spaced q7 samples per pose in [lo, hi] (N,) -> (N, num), cell centres."""
    t = (torch.arange(num, dtype=lo.dtype, device=lo.device) + 0.5) / num
    return lo[:, None] + (hi - lo)[:, None] * t


def select_spread(q: Tensor, valid: Tensor, num: int, tol: float) -> tuple[Tensor, Tensor]:
    """Farthest-point selection of up to `num` distinct candidates per pose.

    q: (N, C, 7), valid: (N, C). The first pick is the valid candidate nearest HOME (L2); each
    next pick maximises the L-infinity joint distance to those already picked, and counts only
    if that distance exceeds `tol`. Returns indices (N, num) and their validity (N, num); valid
    picks come first.
    """
    home = torch.as_tensor(np.array(HOME), dtype=q.dtype, device=q.device)
    neg_inf = torch.tensor(-math.inf, dtype=q.dtype, device=q.device)
    score = torch.where(valid, -((q - home) ** 2).sum(-1), neg_inf)  # (N, C)
    d_min = torch.where(valid, torch.tensor(math.inf, dtype=q.dtype, device=q.device), neg_inf)
    # (7, N, C) joint-major so each joint's slab is contiguous; float32 is ample for a 0.1 rad test.
    q_jm = q.permute(2, 0, 1).to(torch.float32).contiguous()
    d_min = d_min.to(torch.float32)
    picks, picked_ok = [], []
    for i in range(num):
        best, idx = (score if i == 0 else d_min).max(dim=-1)  # (N,)
        picks.append(idx)
        picked_ok.append(torch.isfinite(best) if i == 0 else best > tol + 1e-5)  # slack for float32
        q_pick = q_jm.gather(2, idx[None, :, None].expand(NUM_JOINTS, -1, 1))  # (7, N, 1)
        dist = (q_jm - q_pick).abs_().amax(0)  # (N, C): L-infinity distance to the new pick
        d_min = torch.minimum(d_min, dist)
    return torch.stack(picks, dim=-1), torch.stack(picked_ok, dim=-1)


def fk_error(q: Tensor, R_target: Tensor, p_target: Tensor) -> tuple[Tensor, Tensor]:
    """Position error (m) and rotation angle error (rad) of fk(q) (N, K, 7) vs targets (N, 3, 3), (N, 3)."""
    R, p = fk_tcp_rp(q)  # (N, K, 3, 3), (N, K, 3)
    pos_err = (p - p_target[:, None, :]).norm(dim=-1)
    # ||R - R_t||_F = 2 sqrt(2) sin(theta / 2): well conditioned near theta = 0, unlike acos of the trace.
    chord = (R - R_target[:, None]).flatten(-2).norm(dim=-1) / (2.0 * math.sqrt(2.0))
    return pos_err, 2.0 * torch.asin(chord.clamp(max=1.0))


def _limited_candidates(R7: Tensor, p7: Tensor, q7: Tensor, cfg: IKConfig) -> tuple[Tensor, Tensor]:
    """`analytic_candidates` in padded form (see `to_padded`): q (N, C, 7), valid (N, C)."""
    q, pose = analytic_candidates(R7, p7, q7, model_geometry(), cfg.limit_margin)
    q, valid = to_padded(q, pose, R7.shape[0], cfg.max_candidates)
    return q, valid & torch.isfinite(q).all(-1)


def _select_verified(
    cand: Tensor, valid: Tensor, R_t: Tensor, p_t: Tensor, num: int, cfg: IKConfig
) -> tuple[Tensor, Tensor]:
    """Pick `num` spread candidates per pose and keep those that pass the FK check.

    A pick that fails the check (only near singularities of the closed form) is struck out and
    the selection redone for that pose, at most 3 times. Returns q (N, num, 7), ok (N, num).
    """
    valid = valid.clone()
    rows = torch.arange(cand.shape[0], device=cand.device)
    for _ in range(3):
        idx, picked = select_spread(cand, valid, num, cfg.distinct_tol)
        q = cand[rows[:, None], idx]  # (N, num, 7)
        pos_err, rot_err = fk_error(q, R_t, p_t)
        passed = (pos_err <= cfg.pos_tol) & (rot_err <= cfg.rot_tol)
        failed = picked & ~passed
        if not bool(failed.any()):
            break
        valid[rows[:, None].expand_as(idx)[failed], idx[failed]] = False
    return q, picked & passed


def _refine_grid(cand: Tensor, valid: Tensor, cfg: IKConfig) -> Tensor:
    """Second q7 grid (N, refine_q7) over the span of q7 that gave valid candidates, one step wider."""
    q_lo, q_hi = LIMITS.q_min[6] + cfg.limit_margin, LIMITS.q_max[6] - cfg.limit_margin
    step = (q_hi - q_lo) / cfg.num_q7
    q7 = cand[..., 6]
    lo = torch.where(valid, q7, torch.full_like(q7, math.inf)).amin(-1) - step
    hi = torch.where(valid, q7, torch.full_like(q7, -math.inf)).amax(-1) + step
    return q7_grid(lo.clamp(min=q_lo), hi.clamp(max=q_hi), cfg.refine_q7)


def _solve_chunk(T: Tensor, num: int, cfg: IKConfig) -> tuple[Tensor, Tensor]:
    """IK for poses T (N, 4, 4): q (N, num, 7) and valid (N, num), valid picks first."""
    g = model_geometry()
    T_tcp_link7 = torch.as_tensor(np.linalg.inv(g.T_link7_tcp), dtype=T.dtype, device=T.device)
    T7 = T @ T_tcp_link7  # (N, 4, 4) link7 poses
    R7, p7, R_t, p_t = T7[:, :3, :3], T7[:, :3, 3], T[:, :3, :3], T[:, :3, 3]
    margin = cfg.limit_margin
    lo = T.new_full((T.shape[0],), LIMITS.q_min[6] + margin)
    q7 = q7_grid(lo, lo.new_full(lo.shape, LIMITS.q_max[6] - margin), cfg.num_q7)  # (N, Q)
    cand, valid = _limited_candidates(R7, p7, q7, cfg)
    q, ok = _select_verified(cand, valid, R_t, p_t, num, cfg)
    need = (ok.sum(-1) < num) & valid.any(-1)
    if cfg.refine_q7 > 0 and bool(need.any()):
        q7_fine = _refine_grid(cand[need], valid[need], cfg)
        cand_fine, valid_fine = _limited_candidates(R7[need], p7[need], q7_fine, cfg)
        cand_all = torch.cat([cand[need], cand_fine], dim=1)
        valid_all = torch.cat([valid[need], valid_fine], dim=1)
        q[need], ok[need] = _select_verified(cand_all, valid_all, R_t[need], p_t[need], num, cfg)
    order = torch.argsort((~ok).to(torch.int8), dim=-1, stable=True)  # valid picks first
    q, ok = q.gather(1, order[..., None].expand_as(q)), ok.gather(1, order)
    home = torch.as_tensor(np.array(HOME), dtype=T.dtype, device=T.device)
    return torch.where(ok[..., None], q, home), ok


def ik(T_base_tcp: Tensor, num: int = 12, config: IKConfig | None = None) -> tuple[Tensor, Tensor]:
    """Up to `num` distinct, in-limit joint configurations that put the TCP at each pose.

    T_base_tcp: (..., 4, 4) TCP poses in the base frame (float32/float64, any device).
    Returns q (..., num, 7) and valid (..., num) (bool), in T's dtype and device. The valid
    solutions come first, are spread over the arm's redundancy (farthest-point selection in
    joint space, starting from the one nearest HOME), pairwise distinct (some joint differs by
    more than `config.distinct_tol`, 0.1 rad by default), inside the joint limits, and each
    passes the FK check (`fk(q)` within 5 mm / 0.05 rad of the pose). Invalid slots hold HOME
    (finite, but not a solution). A pose out of reach gets an all-False mask, not an error.

    Not differentiable (the poses are detached). Raises InputError (naming the flat pose index)
    for non-finite entries, a wrong shape, a bottom row other than (0, 0, 0, 1), or a rotation
    part that is not orthonormal with det +1 (tolerance 1e-4).
    """
    cfg = config if config is not None else IKConfig()
    if isinstance(num, bool) or not isinstance(num, int) or num < 1:
        raise InputError(f"num: expected a positive int, got {num!r}")
    check_pose_array(T_base_tcp)
    batch = T_base_tcp.shape[:-2]
    flat = T_base_tcp.detach().reshape(-1, 4, 4)
    qs, oks = [], []
    with torch.no_grad():
        for start in range(0, flat.shape[0], cfg.chunk_size):
            q, ok = _solve_chunk(flat[start : start + cfg.chunk_size], num, cfg)
            qs.append(q)
            oks.append(ok)
    if not qs:
        return flat.new_zeros((*batch, num, NUM_JOINTS)), torch.zeros(
            (*batch, num), dtype=torch.bool, device=flat.device
        )
    return torch.cat(qs).reshape(*batch, num, NUM_JOINTS), torch.cat(oks).reshape(*batch, num)
