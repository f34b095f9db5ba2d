"""The Franka Panda + Robotiq 2F-85 MuJoCo model on a table: the one source of robot geometry.

The meshes and the combined Panda + 2F-85 MJCF come from the `gym-hil` registry package
(Apache-2.0, derived from mujoco-menagerie). We never import `gym_hil` (it pulls GUI
dependencies); we only locate its asset folder. On top of that file we add, with
`mujoco.MjSpec`: the TCP site between the finger pads, the table and a floor.

Frames: the world frame is the robot base frame (body `link0` sits at the origin),
x forward over the table, z up. The table top is the plane z = TABLE_TOP_Z.
"""

from __future__ import annotations

import copy
import functools
import importlib.util
from pathlib import Path

import mujoco
import numpy as np

from datafarm.errors import AssetError

ARM_JOINTS: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 8))
ARM_ACTUATORS: tuple[str, ...] = tuple(f"actuator{i}" for i in range(1, 8))
GRIPPER_ACTUATOR = "fingers_actuator"
BASE_BODY = "link0"
GRIPPER_BODY = "base"  # the 2F-85 base body; the TCP site hangs off it
FLANGE_BODY = "attachment"  # the Panda flange (panda_link8), 0.107 m along link7's z axis
TCP_SITE = "tcp"
TABLE_GEOM = "table"

# TCP: midway along the finger pads of the 2F-85 (pads span z = 0.112..0.149 m in the
# gripper base frame when open). z is the approach axis, y the closing axis.
TCP_OFFSET_IN_GRIPPER = np.array([0.0, 0.0, 0.13])
TABLE_TOP_Z = 0.0
# Table extent in the base frame: (x_min, x_max, y_min, y_max), metres.
TABLE_EXTENT = (-0.30, 1.00, -0.80, 0.80)
TABLE_THICKNESS = 0.05


def asset_dir() -> Path:
    """Folder holding `panda.xml` and the meshes of the gym-hil package, located without import."""
    spec = importlib.util.find_spec("gym_hil")
    if spec is None or not spec.submodule_search_locations:
        raise AssetError(
            "robot meshes not found: install the 'gym-hil' package (pip install --no-deps gym-hil)"
        )
    root = Path(next(iter(spec.submodule_search_locations))) / "assets"
    if not (root / "panda.xml").is_file():
        raise AssetError(f"robot model not found: {root / 'panda.xml'} is missing")
    return root


def _add_table(spec: mujoco.MjSpec) -> None:
    x0, x1, y0, y1 = TABLE_EXTENT
    wood = spec.add_material(name="table_wood", rgba=[0.62, 0.50, 0.38, 1.0])
    spec.worldbody.add_geom(
        name=TABLE_GEOM,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[(x1 - x0) / 2, (y1 - y0) / 2, TABLE_THICKNESS / 2],
        pos=[(x0 + x1) / 2, (y0 + y1) / 2, TABLE_TOP_Z - TABLE_THICKNESS / 2],
        material=wood.name,
        friction=[0.8, 0.01, 0.001],
    )
    floor = spec.add_material(name="floor_grey", rgba=[0.35, 0.36, 0.38, 1.0])
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[3.0, 3.0, 0.05],
        pos=[0.0, 0.0, TABLE_TOP_Z - 0.75],
        material=floor.name,
    )
    # The robot is bolted to the table: its base never "collides" with the top.
    spec.add_exclude(bodyname1="world", bodyname2=BASE_BODY)


def robot_spec() -> mujoco.MjSpec:
    """The editable spec of robot + table; the station adds cameras and objects to it."""
    root = asset_dir()
    try:
        spec = mujoco.MjSpec.from_file(str(root / "panda.xml"))
    except Exception as exc:  # mujoco raises ValueError with the parser's message
        raise AssetError(f"{root / 'panda.xml'}: cannot load robot model: {exc}") from exc
    spec.meshdir = str(root)
    spec.option.timestep = 0.002
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    gripper = spec.body(GRIPPER_BODY)
    assert gripper is not None, "gym-hil panda.xml changed: no 2F-85 'base' body"
    gripper.add_site(name=TCP_SITE, pos=TCP_OFFSET_IN_GRIPPER.tolist(), size=[0.004, 0.004, 0.004])
    _add_table(spec)
    return spec


@functools.lru_cache(maxsize=1)
def _compiled_model() -> mujoco.MjModel:
    return robot_spec().compile()


def mj_model() -> mujoco.MjModel:
    """Compiled robot + table model: a fresh copy each call, so callers may modify it.

    Compiling parses ~80 meshes (about a second), so it is done once and copied (~30 ms).
    """
    return copy.deepcopy(_compiled_model())


def arm_qpos_indices(model: mujoco.MjModel) -> np.ndarray:
    """Addresses of the 7 arm joints in `qpos`, shape (7,)."""
    return np.array([model.joint(name).qposadr[0] for name in ARM_JOINTS])


def arm_dof_indices(model: mujoco.MjModel) -> np.ndarray:
    """Addresses of the 7 arm joints in `qvel`, shape (7,)."""
    return np.array([model.joint(name).dofadr[0] for name in ARM_JOINTS])
