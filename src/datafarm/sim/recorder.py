"""Recording a simulated rollout at F = 15 Hz: DROID observations, actions, images and the trace.

Per recorded frame (`Recorder.capture`):

* `joint_position` (7) rad and `gripper_position` (0 open .. 1 closed, measured from the 2F-85
  driver joint), `cartesian_position` (6): the TCP site's [x, y, z] and extrinsic x-y-z Euler
  angles [roll, pitch, yaw] (R = Rz(yaw) Ry(pitch) Rx(roll)), as the synthetic corpus records;
* optionally the three cameras at 180 x 320 RGB uint8 (rendering is most of the cost, so
  images are taken only at the recording rate and can be switched off);
* the task objects' state for the rubric (`frame_objects`, `frame_relations`).

`record_action` stores the action sent at that frame (`datafarm.sim.droid.run_frames`): the
7 joint velocities and the gripper position command, exactly as the robot received them.
`finish()` turns the frames into an `Episode` for `LeRobotWriter` (timestamps k / F, the sent
actions (T, 8)), the images keyed by the writer's feature names, the commanded joint targets
(DROID's `action_dict["joint_position"]`: the measured q plus the action's delta) and the
`RolloutTrace`.

Contacts are classified once per model (`ContactIndex`): every collision geom belongs to a task
object, the table, the floor, a finger pad, the rest of a finger linkage, the gripper base,
an arm link, or something else.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from types import TracebackType

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from datafarm.errors import ConfigError, InputError
from datafarm.rates import F_HZ
from datafarm.reference.episode import Episode
from datafarm.robot.model import BASE_BODY, TABLE_GEOM
from datafarm.sim.control import gripper_position
from datafarm.sim.droid import ACTION_DIM, joint_velocity_to_delta
from datafarm.sim.render import CameraRenderer
from datafarm.sim.station import CAMERAS, EXTERIOR_1, EXTERIOR_2, WRIST, Station
from datafarm.tasks.rubric import RolloutTrace

# LeRobot feature name of each station camera (the names openpi's DROID example reads).
IMAGE_FEATURES: dict[str, str] = {
    EXTERIOR_1: "exterior_image_1_left",
    EXTERIOR_2: "exterior_image_2_left",
    WRIST: "wrist_image_left",
}

# Owner codes of non-object geoms in `ContactIndex.geom_owner` (objects are 0 .. n-1).
TABLE, FLOOR, LEFT_PAD, RIGHT_PAD, FINGER, GRIPPER_BASE, ARM, OTHER = range(-1, -9, -1)
ROBOT_CODES = (LEFT_PAD, RIGHT_PAD, FINGER, GRIPPER_BASE, ARM)  # consecutive: a range test finds them
ARM_BODIES = tuple(f"link{i}" for i in range(8))
PAD_BODIES = {"left_pad": LEFT_PAD, "right_pad": RIGHT_PAD}
FINGER_PREFIXES = ("left_", "right_")


@dataclass(frozen=True)
class ContactIndex:
    """Who owns each geom of a station model, for classifying contacts.

    geom_owner: (ngeom,) int, object index 0..n-1 or one of TABLE, FLOOR, LEFT_PAD, RIGHT_PAD,
    FINGER, GRIPPER_BASE, ARM, OTHER. body: (n,) object body ids. qpos_adr, dof_adr: (n,) start
    of each object's free joint in qpos / qvel. obj_geoms: (G,) geom ids of all objects,
    obj_geom_owner: (G,) their object index.
    """

    names: tuple[str, ...]
    kinds: tuple[str, ...]
    geom_owner: np.ndarray
    body: np.ndarray
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    obj_geoms: np.ndarray
    obj_geom_owner: np.ndarray

    @property
    def num_objects(self) -> int:
        return len(self.names)


def _robot_code(model: mujoco.MjModel, body: int) -> int | None:
    """Owner code of a body of the robot (the subtree of the base link), None if not the robot's."""
    if model.body_rootid[body] != model.body(BASE_BODY).id:
        return None
    name = model.body(body).name
    if name in PAD_BODIES:
        return PAD_BODIES[name]
    if name in ARM_BODIES:
        return ARM
    return FINGER if name.startswith(FINGER_PREFIXES) else GRIPPER_BASE


def contact_index(station: Station) -> ContactIndex:
    """Build the `ContactIndex` of a station (once per model)."""
    m = station.model
    names = station.object_names
    body = np.array([m.body(name).id for name in names], dtype=int)
    owner = np.full(m.ngeom, OTHER, dtype=int)
    for g in range(m.ngeom):
        b = int(m.geom_bodyid[g])
        code = _robot_code(m, b)
        owner[g] = OTHER if code is None else code
    owner[m.geom(TABLE_GEOM).id] = TABLE
    owner[m.geom("floor").id] = FLOOR
    for i, b in enumerate(body):
        owner[m.body_geomadr[b] : m.body_geomadr[b] + m.body_geomnum[b]] = i
    obj_geoms = np.flatnonzero(owner >= 0)
    joints = [m.body_jntadr[b] for b in body]
    for name, j in zip(names, joints, strict=True):
        if j < 0 or m.jnt_type[j] != mujoco.mjtJoint.mjJNT_FREE:
            raise InputError(f"object {name!r} has no free joint")
    return ContactIndex(
        names=names,
        kinds=tuple(o.kind for o in station.objects),
        geom_owner=owner,
        body=body,
        qpos_adr=np.array([m.jnt_qposadr[j] for j in joints], dtype=int),
        dof_adr=np.array([m.jnt_dofadr[j] for j in joints], dtype=int),
        obj_geoms=obj_geoms,
        obj_geom_owner=owner[obj_geoms],
    )


def contact_owners(index: ContactIndex, data: mujoco.MjData) -> np.ndarray:
    """Owner codes of both geoms of every active contact: (ncon, 2) int."""
    geoms = np.asarray(data.contact.geom[: data.ncon], dtype=int).reshape(-1, 2)
    return index.geom_owner[geoms]


def frame_relations(index: ContactIndex, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contacts of the current state: touching (n, n) bool (symmetric), on_table (n,), held (n,).

    held[i]: both finger pads touch object i. Uses the contacts of the last forward pass.
    """
    n = index.num_objects
    own = contact_owners(index, data)  # (ncon, 2)
    a, b = own[:, 0], own[:, 1]
    touching = np.zeros((n, n), dtype=bool)
    pair = (a >= 0) & (b >= 0) & (a != b)
    touching[a[pair], b[pair]] = True
    touching[b[pair], a[pair]] = True

    def touches(code: int) -> np.ndarray:
        out = np.zeros(n, dtype=bool)
        out[b[(a == code) & (b >= 0)]] = True
        out[a[(b == code) & (a >= 0)]] = True
        return out

    return touching, touches(TABLE), touches(LEFT_PAD) & touches(RIGHT_PAD)


def geom_lowest_z(types: np.ndarray, sizes: np.ndarray, xpos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    """Lowest world z of primitive geoms: types (G,), sizes (G, 3), xpos (G, 3), xmat (G, 9) -> (G,).

    Hand-written support functions (MuJoCo's AABBs are in the geom frame, not the world's):
    box: sum_i |R_zi| s_i; sphere: r; capsule: h |R_zz| + r; cylinder: h |R_zz| + r sqrt(1 - R_zz^2).
    """
    rz = np.asarray(xmat).reshape(-1, 3, 3)[:, 2, :]  # (G, 3) world-z component of each local axis
    r, h = sizes[:, 0], sizes[:, 1]
    czz = np.abs(rz[:, 2])
    depth = np.select(
        [
            types == mujoco.mjtGeom.mjGEOM_BOX,
            types == mujoco.mjtGeom.mjGEOM_SPHERE,
            types == mujoco.mjtGeom.mjGEOM_CAPSULE,
            types == mujoco.mjtGeom.mjGEOM_CYLINDER,
        ],
        [
            np.sum(np.abs(rz) * sizes, axis=1),
            r,
            h * czz + r,
            h * czz + r * np.sqrt(np.clip(1.0 - czz**2, 0.0, 1.0)),
        ],
        default=np.nan,
    )
    if np.any(np.isnan(depth)):
        raise InputError(
            f"geom_lowest_z: unsupported geom types {sorted(set(types[np.isnan(depth)].tolist()))}"
        )
    return xpos[:, 2] - depth


def frame_objects(
    index: ContactIndex, model: mujoco.MjModel, data: mujoco.MjData
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Object state now: poses (n, 7) [xyz, wxyz], com (n, 3), lowest_z (n,), speed (n,)."""
    poses = data.qpos[index.qpos_adr[:, None] + np.arange(7)]  # (n, 7)
    com = data.xipos[index.body].copy()  # (n, 3)
    speed = np.linalg.norm(data.qvel[index.dof_adr[:, None] + np.arange(3)], axis=1)  # (n,)
    g = index.obj_geoms
    z = geom_lowest_z(model.geom_type[g], model.geom_size[g], data.geom_xpos[g], data.geom_xmat[g])  # (G,)
    lowest = np.full(index.num_objects, np.inf)
    np.minimum.at(lowest, index.obj_geom_owner, z)
    return poses, com, lowest, speed


def cartesian_from_tcp(p: np.ndarray, R: np.ndarray) -> np.ndarray:
    """[x, y, z, roll, pitch, yaw] (T, 6) from TCP positions p (T, 3) and rotations R (T, 3, 3)."""
    return np.concatenate([p, Rotation.from_matrix(R).as_euler("xyz")], axis=1)


@dataclass(frozen=True)
class RecorderConfig:
    """fps: recording rate (DROID: 15 Hz). images: render the cameras. cameras: which ones."""

    fps: float = F_HZ
    images: bool = True
    cameras: tuple[str, ...] = CAMERAS

    def __post_init__(self) -> None:
        if not self.fps > 0.0:
            raise ConfigError(f"RecorderConfig.fps must be > 0, got {self.fps}")
        unknown = [c for c in self.cameras if c not in IMAGE_FEATURES]
        if unknown:
            raise ConfigError(
                f"RecorderConfig.cameras: unknown cameras {unknown}; known: {list(IMAGE_FEATURES)}"
            )


@dataclass(frozen=True)
class Recording:
    """What `Recorder.finish` returns.

    episode: the DROID-convention episode (actions (T, 8), cartesian_position (T, 6)).
    images: LeRobot feature name -> (T, 180, 320, 3) uint8, or None when recorded without images.
    trace: the rubric's `RolloutTrace`. action_joint_position: (T, 7) the commanded joint
    targets (measured q plus the action's delta). gripper_command: (T,) the gripper command
    sent. sim_time: (T,) s, the physics time of each frame since the recording started (within
    half a physics step of episode.timestamp).
    """

    episode: Episode
    images: dict[str, np.ndarray] | None
    trace: RolloutTrace
    action_joint_position: np.ndarray
    gripper_command: np.ndarray
    sim_time: np.ndarray

    @property
    def num_frames(self) -> int:
        return self.episode.num_frames


class Recorder:
    """Accumulates frames of one station's rollout; owns the camera renderer (close it, or use `with`).

    render_seconds / capture_seconds: wall time spent rendering / in `capture` altogether.
    """

    def __init__(
        self, station: Station, instruction: str = "", source: str = "", config: RecorderConfig | None = None
    ) -> None:
        self.station = station
        self.instruction = instruction
        self.source = source
        self.config = config or RecorderConfig()
        self.index = contact_index(station)
        self._renderer = CameraRenderer(station.model, self.config.cameras) if self.config.images else None
        self._frames: dict[str, list[np.ndarray]] = {}
        self._images: dict[str, list[np.ndarray]] = {c: [] for c in self.config.cameras}
        self._actions: list[np.ndarray] = []
        self.render_seconds = 0.0
        self.capture_seconds = 0.0

    @property
    def num_frames(self) -> int:
        return len(self._frames.get("sim_time", []))

    def _append(self, **values: np.ndarray | float) -> None:
        for key, value in values.items():
            self._frames.setdefault(key, []).append(np.asarray(value, dtype=float).copy())

    def capture(self, sim_time: float) -> None:
        """Record the current state as the next frame (runs mj_forward so everything is current)."""
        t0 = time.perf_counter()
        st, m, d = self.station, self.station.model, self.station.data
        mujoco.mj_forward(m, d)
        T_tcp = st.T_world_tcp()
        poses, com, lowest, speed = frame_objects(self.index, m, d)
        touching, on_table, held = frame_relations(self.index, d)
        self._append(
            sim_time=sim_time, q=st.arm_q(), gripper=gripper_position(st),
            p_tcp=T_tcp[:3, 3], R_tcp=T_tcp[:3, :3], poses=poses, com=com, lowest=lowest, speed=speed,
            touching=touching, on_table=on_table, held=held,
        )  # fmt: skip
        if self._renderer is not None:
            t1 = time.perf_counter()
            for name, img in self._renderer.render(d).items():
                self._images[name].append(img)
            self.render_seconds += time.perf_counter() - t1
        self.capture_seconds += time.perf_counter() - t0

    def record_action(self, action: np.ndarray) -> None:
        """Record the action (8,) sent at the last captured frame."""
        a = np.asarray(action, dtype=float)
        if a.shape != (ACTION_DIM,) or len(self._actions) != self.num_frames - 1:
            raise InputError(
                f"Recorder.record_action: one action (8,) per captured frame, got {a.shape} "
                f"with {len(self._actions)} actions for {self.num_frames} frames"
            )
        self._actions.append(a.copy())

    def _stack(self, key: str) -> np.ndarray:
        return np.stack(self._frames[key])

    def finish(self) -> Recording:
        """The recording so far; InputError if no frame was captured or a frame has no action."""
        if self.num_frames == 0:
            raise InputError("Recorder.finish: no frame was captured")
        if len(self._actions) != self.num_frames:
            raise InputError(f"Recorder.finish: {self.num_frames} frames but {len(self._actions)} actions")
        q, actions = self._stack("q"), np.stack(self._actions)  # (T, 7), (T, 8)
        T = q.shape[0]
        episode = Episode(
            joint_position=q,
            gripper_position=self._stack("gripper"),
            timestamp=np.arange(T) / self.config.fps,
            instruction=self.instruction,
            source=self.source,
            cartesian_position=cartesian_from_tcp(self._stack("p_tcp"), self._stack("R_tcp")),
            actions=actions,
        )
        trace = RolloutTrace(
            names=self.index.names, kinds=self.index.kinds, time=episode.timestamp,
            poses=self._stack("poses"), com=self._stack("com"), lowest_z=self._stack("lowest"),
            speed=self._stack("speed"), touching=self._stack("touching").astype(bool),
            on_table=self._stack("on_table").astype(bool), held=self._stack("held").astype(bool),
        )  # fmt: skip
        images = None
        if self.config.images:
            images = {IMAGE_FEATURES[c]: np.stack(frames) for c, frames in self._images.items()}
        target = q + joint_velocity_to_delta(actions[:, :7])
        return Recording(episode, images, trace, target, actions[:, 7].copy(), self._stack("sim_time"))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> Recorder:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
