"""The gripper really grasps and lifts every task object in MuJoCo.

For each object kind: place it on the table, compute a top-down grasp from its geometry (toys
and the banana across the body; plate, bowls and tray at the rim nearest the robot), get arm
configurations with `datafarm.robot.ik`, move there under joint impedance, close, lift 10 cm,
and check that the object rose with the gripper and is still held between the pads.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

from datafarm.planning.grasps import GraspConfig, finger_support_clearance, object_grasps
from datafarm.planning.tamp import PlannerConfig
from datafarm.robot import HOME, ik
from datafarm.sim.control import Controller, gripper_position
from datafarm.sim.execute import ExecutionConfig
from datafarm.sim.station import PAD_LENGTH, Station, pad_tip_depth
from datafarm.tasks.objects import (
    CATALOG,
    Banana,
    ObjectKind,
    ObjectPlacement,
    PlushToy,
    RoundContainer,
    Tray,
)

LIFT = 0.10
TIP_MARGIN = 0.003  # pad tips stay this far above the table or a container's floor
RIM_CONTACT = 0.025  # how much of a rim wall the pads cover


def _T(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def _top_down(closing_axis: np.ndarray, p: np.ndarray) -> np.ndarray:
    """T_obj_tcp (4, 4): approach straight down (tcp z = -z), fingers closing along `closing_axis`."""
    y = closing_axis / np.linalg.norm(closing_axis)
    z = np.array([0.0, 0.0, -1.0])
    return _T(np.stack([np.cross(y, z), y, z], axis=1), p)


def grasp_in_object(kind: ObjectKind, p_obj_base_xy: np.ndarray) -> np.ndarray:
    """A top-down grasp T_obj_tcp (4, 4) for `kind`; rims are taken on the side facing the base.

    p_obj_base_xy: (2,) where the robot base is, in the object frame.
    The TCP height puts the pads' tips, at the grasp's closing width, TIP_MARGIN above whatever
    is below them (table or floor); toys and the banana are pinched at their widest line.
    """
    if isinstance(kind, PlushToy | Banana):
        tip = max(TIP_MARGIN, kind.grasp_z - PAD_LENGTH / 2.0)
        return _top_down(
            np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, tip + pad_tip_depth(kind.grasp_width)])
        )
    assert isinstance(kind, RoundContainer | Tray)
    tip = max(kind.floor_thickness + TIP_MARGIN, kind.wall_height - RIM_CONTACT)
    z_tcp = tip + pad_tip_depth(kind.wall_thickness)
    toward_base = p_obj_base_xy / np.linalg.norm(p_obj_base_xy)  # object frame, (2,)
    if isinstance(kind, RoundContainer):
        radial = np.array([*toward_base, 0.0])
        return _top_down(radial, np.array([*(kind.wall_radius * toward_base), z_tcp]))
    hx, hy = kind.half_extents
    t = kind.wall_thickness
    if abs(toward_base[0]) * hy >= abs(toward_base[1]) * hx:  # the short wall faces the base
        normal = np.array([math.copysign(1.0, toward_base[0]), 0.0, 0.0])
        centre = normal * (hx - t / 2.0)
    else:
        normal = np.array([0.0, math.copysign(1.0, toward_base[1]), 0.0])
        centre = normal * (hy - t / 2.0)
    return _top_down(normal, np.array([centre[0], centre[1], z_tcp]))


def nearest_ik(T_base_tcp: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """The valid IK solution (7,) nearest `q_ref` (7,) in joint space."""
    q, valid = ik(torch.as_tensor(T_base_tcp, dtype=torch.float64), num=12)
    q, valid = q.numpy(), valid.numpy()
    assert valid.any(), f"no IK solution for the grasp at {T_base_tcp[:3, 3]}"
    dist = np.linalg.norm(q - q_ref, axis=-1) + np.where(valid, 0.0, np.inf)
    return q[int(np.argmin(dist))]


def _pads_touching(station: Station, name: str) -> set[str]:
    m, d = station.model, station.data
    bodies = {m.body("left_pad").id: "left", m.body("right_pad").id: "right"}
    obj = m.body(name).id
    touching = set()
    for c in d.contact[: d.ncon]:
        b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
        for pad, other in ((b1, b2), (b2, b1)):
            if pad in bodies and other == obj:
                touching.add(bodies[pad])
    return touching


def _touches_table(station: Station, name: str) -> bool:
    m, d = station.model, station.data
    table, obj = m.geom("table").id, m.body(name).id
    return any(
        {c.geom1, c.geom2} & {table} and obj in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2])
        for c in d.contact[: d.ncon]
    )


# One placement per kind inside the workspace, with varied positions and headings.
PLACEMENTS = {
    "blue_elephant": (0.50, 0.10, 0.7),
    "brown_plush": (0.60, -0.15, -1.2),
    "pink_plush": (0.45, -0.05, 2.5),
    "banana": (0.55, 0.20, 0.4),
    "plate": (0.50, -0.10, 1.0),
    "blue_bowl": (0.55, 0.15, -0.5),
    "green_bowl": (0.45, -0.20, 2.0),
    "wooden_tray": (0.55, 0.05, 0.3),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CATALOG))
def test_gripper_lifts_object(name: str) -> None:
    torch.set_num_threads(1)
    x, y, yaw = PLACEMENTS[name]
    station = Station([ObjectPlacement.on_table(name, x, y, yaw)])
    ctl = Controller(station)
    ctl.hold(HOME, 0.5)  # let the object settle

    T_world_obj = station.T_world_object(name)
    p_obj_base = (np.linalg.inv(T_world_obj) @ np.array([0.0, 0.0, T_world_obj[2, 3], 1.0]))[:2]
    T_grasp = T_world_obj @ grasp_in_object(CATALOG[name], p_obj_base)
    T_above = T_grasp.copy()
    T_above[2, 3] += LIFT
    q_grasp = nearest_ik(T_grasp, HOME)
    q_above = nearest_ik(T_above, q_grasp)

    ctl.move_to(q_above, 1.5)
    ctl.move_to(q_grasp, 1.0, settle=0.3)
    assert _pads_touching(station, name) <= {"left", "right"}
    ctl.set_gripper(1.0, 0.8, q_grasp)
    z_obj0, z_tcp0 = station.T_world_object(name)[2, 3], station.T_world_tcp()[2, 3]
    assert _pads_touching(station, name) == {"left", "right"}, "both pads should touch after closing"

    ctl.move_to(q_above, 1.5, settle=0.5)
    z_obj1, z_tcp1 = station.T_world_object(name)[2, 3], station.T_world_tcp()[2, 3]
    assert z_tcp1 - z_tcp0 == pytest.approx(LIFT, abs=0.01)
    assert z_obj1 - z_obj0 > 0.08, f"{name} rose {z_obj1 - z_obj0:.3f} m"
    assert abs((z_obj1 - z_obj0) - (z_tcp1 - z_tcp0)) < 0.02, "object should rise with the gripper"
    assert _pads_touching(station, name) == {"left", "right"}, "still held between both pads"
    assert not _touches_table(station, name)
    assert gripper_position(station) < 0.99, "fingers closed on the object, not on air"
    # Held steadily: over another half second the object stays put relative to the TCP.
    T_tcp_obj = np.linalg.inv(station.T_world_tcp()) @ station.T_world_object(name)
    ctl.hold(q_above, 0.5)
    T_tcp_obj_later = np.linalg.inv(station.T_world_tcp()) @ station.T_world_object(name)
    assert np.linalg.norm(T_tcp_obj_later[:3, 3] - T_tcp_obj[:3, 3]) < 0.005


def _pads_on_table(station: Station) -> tuple[float, float]:
    """Normal force (N) of the pads' contacts with the table, and the pad boxes' lowest z (m)."""
    m, d = station.model, station.data
    table, pads = m.geom("table").id, {m.body("left_pad").id, m.body("right_pad").id}
    force, f6 = 0.0, np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        if table in (c.geom1, c.geom2) and {m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]} & pads:
            mujoco.mj_contactForce(m, d, i, f6)
            force += f6[0]
    corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
    z = min(
        float((d.geom_xpos[g] + (corners * m.geom_size[g]) @ d.geom_xmat[g].reshape(3, 3).T)[:, 2].min())
        for g in (m.geom(f"{side}_pad{k}").id for side in ("left", "right") for k in (1, 2))
    )
    return force, z


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "height", "tilt_deg", "through"),
    [
        ("pink_plush", 0.0, -20.0, True),  # predicted 1.9 mm through the table
        ("pink_plush", 0.015, -20.0, False),  # 1.3 cm clear
        ("banana", 0.015, 0.0, False),  # 1.4 mm clear: the banana's highest row
        ("banana", 0.008, 0.0, True),  # 5.6 mm through
    ],
)
def test_finger_support_clearance_predicts_the_pads_closing_on_the_table(
    name: str, height: float, tilt_deg: float, through: bool
) -> None:
    """Closing at a grasp the planner's finger check puts through the table presses the pads into
    it harder than the executor allows; at one it puts clear, the pads stop where it says."""
    torch.set_num_threads(1)
    config = GraspConfig(offsets=(0.0,), height_offsets=(height,), tilts_deg=(tilt_deg,))
    grasp = object_grasps(CATALOG[name], config)
    predicted = float(finger_support_clearance(grasp)[0])
    station = Station([ObjectPlacement.on_table(name, *PLACEMENTS[name])])
    ctl = Controller(station)
    ctl.hold(HOME, 0.5)
    T_grasp = station.T_world_object(name) @ grasp.T_obj_tcp[0].numpy()
    T_pre = T_grasp.copy()
    T_pre[:3, 3] -= 0.10 * T_grasp[:3, 2]  # back along the approach axis
    q_grasp = nearest_ik(T_grasp, HOME)
    ctl.move_to(nearest_ik(T_pre, q_grasp), 1.5)
    ctl.move_to(q_grasp, 1.0, settle=0.3)
    ctl.set_gripper(1.0)
    force, z_min = 0.0, np.inf
    for _ in range(ctl.steps_for(0.8)):
        ctl.step(q_grasp)
        f, z = _pads_on_table(station)
        force, z_min = max(force, f), min(z_min, z)
    if through:
        assert predicted < 0.0 and force > ExecutionConfig().table_force_max
    else:
        assert predicted > PlannerConfig().finger_clearance and force == 0.0
        assert z_min == pytest.approx(predicted, abs=0.001)  # the prediction is the pads' real height
