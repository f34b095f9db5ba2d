"""A simulated VR teleoperator: the human half of the synthetic reference corpus.

The operator holds a VR controller and moves the robot's TCP over a tabletop. What it
produces is a *Cartesian command* c(t) = (x, y, z, yaw, tilt_x, tilt_y) as a function of time,
plus trigger (gripper) events. The command is built the way motor-control studies describe
human reaching, not the way a planner moves (this module must not share code with the
planner: the point of the project is that planner motion differs from human motion):

- Overlapping minimum-jerk submovements (Flash & Hogan 1985; Novak et al. 2000):
  c(t) = c0 + sum_i A_i s((t - t0_i) / D_i), s(u) = 10u^3 - 15u^4 + 6u^5 clamped to [0, 1],
  so every submovement has a bell-shaped speed profile.
- Transit movements pass a via-point (up and over, with a lateral bow), which curves the path;
  the second submovement starts before the first ends. Durations grow with the turning angle,
  so the operator is slower where the path is curvier (the speed-curvature or "two-thirds
  power" law, Lacquaniti et al. 1983).
- Near a target the primary movement lands off by a few millimetres to centimetres and
  corrective submovements follow at about 1-2 per second (Meyer et al. 1988).
- Approaches to gripper events are slow: a final creep of 1-3 cm, the trigger pulled near its
  end, short pauses, a slow lift-off.
- Physiological hand tremor: 8-12 Hz, 50-200 micrometres, on the position command.
- Each operator has a profile (speed, hesitancy, correction rate, tremor, accuracy, wrist
  mobility), so the corpus holds the variation between people that DROID's ~50 operators give.
- The wrist turns like a human rotating the controller: yaw toward the grasp (choosing the
  nearer of the two symmetric grasps) and small tilts, spread over the transit.

Orientation is (yaw, tilt_x, tilt_y) relative to the TCP orientation at the DROID reset
posture: R_base_tcp = Rx(tilt_x) @ Ry(tilt_y) @ Rz(yaw) @ R_base_tcp(HOME), so zero angles
are the reset's top-down grasp. Frames: the robot base frame (x forward, y left, z up; the
table top is z = 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from datafarm.errors import ConfigError

# Object positions on the table (base frame, m): the brief's workspace, cut to the arm's reach.
TABLE_X = (0.35, 0.75)
TABLE_Y = (-0.35, 0.35)
MAX_REACH_XY = 0.78  # objects farther than this from the base axis are redrawn
MIN_OBJECT_GAP = 0.10
MIN_TCP_Z = 0.015  # fingertips stay above the table top
GRIPPER_STROKE = 0.085  # Robotiq 2F-85 opening, m
OBJECT_NAMES = ("marker", "cup", "block", "sponge", "banana", "toy", "bottle", "spoon", "can", "apple")
CONTAINER_NAMES = ("plate", "bowl", "tray", "box")


def min_jerk(u: np.ndarray) -> np.ndarray:
    """The minimum-jerk profile s(u) = 10u^3 - 15u^4 + 6u^5 with u clamped to [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


# ---------------------------------------------------------------------------------------------
# Operators


@dataclass(frozen=True)
class OperatorProfile:
    """One simulated person.

    speed: movement speed factor (durations are divided by it).
    hesitancy: 0..1, scales pauses and the chance of stopping between phases.
    correction_rate: corrective submovements per second while homing in on a target.
    tremor_amplitude: m, per-axis amplitude of the 8-12 Hz tremor.
    tremor_frequency: Hz, the centre of this person's tremor band.
    accuracy: endpoint error of a primary submovement as a fraction of its amplitude.
    wrist: scale of wrist yaw / tilt variation.
    drift: m, amplitude of the slow (0.1-0.6 Hz) wander of a hand held in the air.
    """

    speed: float
    hesitancy: float
    correction_rate: float
    tremor_amplitude: float
    tremor_frequency: float
    accuracy: float
    wrist: float
    drift: float


@dataclass(frozen=True)
class OperatorConfig:
    """Ranges the operator profiles are drawn from (uniform), and episode length bounds."""

    speed: tuple[float, float] = (0.7, 1.25)
    hesitancy: tuple[float, float] = (0.0, 1.0)
    correction_rate: tuple[float, float] = (1.0, 2.0)
    tremor_amplitude: tuple[float, float] = (50e-6, 200e-6)
    tremor_frequency: tuple[float, float] = (8.5, 11.5)
    accuracy: tuple[float, float] = (0.03, 0.10)
    wrist: tuple[float, float] = (0.5, 1.5)
    drift: tuple[float, float] = (0.001, 0.004)
    min_duration: float = 8.0
    max_duration: float = 40.0
    pick_place_fraction: float = 0.8
    double_pick_fraction: float = 0.25

    def __post_init__(self) -> None:
        for name in ("speed", "hesitancy", "correction_rate", "tremor_amplitude", "tremor_frequency"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                raise ConfigError(f"OperatorConfig.{name}: need 0 <= low <= high, got {(lo, hi)}")
        if self.tremor_frequency[0] < 8.0 or self.tremor_frequency[1] > 12.0:
            raise ConfigError(
                f"OperatorConfig.tremor_frequency must lie in [8, 12] Hz, got {self.tremor_frequency}"
            )
        if not 0 < self.min_duration < self.max_duration:
            raise ConfigError(
                f"need 0 < min_duration < max_duration, got {self.min_duration}, {self.max_duration}"
            )
        if not 0 <= self.pick_place_fraction <= 1 or not 0 <= self.double_pick_fraction <= 1:
            raise ConfigError("pick_place_fraction and double_pick_fraction must lie in [0, 1]")


def sample_operator(rng: np.random.Generator, cfg: OperatorConfig) -> OperatorProfile:
    """Draw one operator profile from the ranges of `cfg`."""

    def u(rng_range: tuple[float, float]) -> float:
        return float(rng.uniform(*rng_range))

    return OperatorProfile(
        speed=u(cfg.speed),
        hesitancy=u(cfg.hesitancy),
        correction_rate=u(cfg.correction_rate),
        tremor_amplitude=u(cfg.tremor_amplitude),
        tremor_frequency=u(cfg.tremor_frequency),
        accuracy=u(cfg.accuracy),
        wrist=u(cfg.wrist),
        drift=u(cfg.drift),
    )


# ---------------------------------------------------------------------------------------------
# The script: submovements, tremor and trigger events


@dataclass(frozen=True)
class Tremor:
    """Band-limited hand motion on the position command: per axis a sum of sinusoids.

    Used for the 8-12 Hz physiological tremor and for the slow drift of the hand.

    freqs, phases, gains: (3, K). envelope_freq, envelope_phase: (3,) slow amplitude modulation.
    """

    freqs: np.ndarray
    phases: np.ndarray
    gains: np.ndarray
    envelope_freq: np.ndarray
    envelope_phase: np.ndarray

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """t: (N,) s -> tremor displacement (N, 3) m."""
        arg = 2 * np.pi * self.freqs[None] * t[:, None, None] + self.phases[None]  # (N, 3, K)
        wave = (self.gains[None] * np.sin(arg)).sum(-1)  # (N, 3)
        env = 1.0 + 0.3 * np.sin(2 * np.pi * self.envelope_freq * t[:, None] + self.envelope_phase)
        return wave * env


def sample_tremor(rng: np.random.Generator, op: OperatorProfile, n_components: int = 3) -> Tremor:
    """Tremor of operator `op`: components within +-1 Hz of its centre (kept inside 8-12 Hz)."""
    freqs = np.clip(op.tremor_frequency + rng.uniform(-1.0, 1.0, (3, n_components)), 8.0, 12.0)
    # Equal-power components with random phases: the per-axis RMS is about amplitude / sqrt(2),
    # that of a sinusoid of that amplitude.
    gains = np.full((3, n_components), op.tremor_amplitude / np.sqrt(n_components))
    return Tremor(
        freqs=freqs,
        phases=rng.uniform(0, 2 * np.pi, (3, n_components)),
        gains=gains,
        envelope_freq=rng.uniform(0.1, 0.4, 3),
        envelope_phase=rng.uniform(0, 2 * np.pi, 3),
    )


def sample_drift(rng: np.random.Generator, op: OperatorProfile, n_components: int = 4) -> Tremor:
    """Slow wander of the hand (0.1-0.6 Hz, amplitude op.drift): nobody holds a controller still."""
    return Tremor(
        freqs=rng.uniform(0.1, 0.6, (3, n_components)),
        phases=rng.uniform(0, 2 * np.pi, (3, n_components)),
        gains=np.full((3, n_components), op.drift / np.sqrt(n_components)) * [[1.0], [1.0], [0.5]],
        envelope_freq=rng.uniform(0.05, 0.2, 3),
        envelope_phase=rng.uniform(0, 2 * np.pi, 3),
    )


@dataclass(frozen=True)
class GripperEvent:
    """A trigger pull (close, target 1) or release (open, target 0) at `time`.

    stop: where the fingers stop when closing (on an object narrower than the stroke), in [0, 1].
    """

    time: float
    close: bool
    stop: float = 1.0


@dataclass(frozen=True)
class OperatorScript:
    """Everything one episode's operator does.

    start: (6,) command at t = 0 (x, y, z, yaw, tilt_x, tilt_y).
    t0, durations: (N,) submovement onsets and durations (s). amplitudes: (N, 6).
    """

    start: np.ndarray
    t0: np.ndarray
    durations: np.ndarray
    amplitudes: np.ndarray
    tremor: Tremor
    drift: Tremor
    gripper_events: tuple[GripperEvent, ...]
    duration: float
    instruction: str
    kind: str
    operator: int

    def command(self, t: np.ndarray, tremor: bool = True) -> np.ndarray:
        """The Cartesian command at times t: (N,) -> (N, 6); drift and tremor add to x, y, z."""
        u = (t[:, None] - self.t0[None]) / self.durations[None]  # (N, S)
        c = self.start[None] + min_jerk(u) @ self.amplitudes  # (N, 6)
        # The drift fades in over the first second: episodes start exactly at the reset pose.
        c[:, :3] += self.drift(t) * np.clip(t, 0.0, 1.0)[:, None]
        if tremor:
            c[:, :3] += self.tremor(t)
        return c

    @property
    def submovements_per_second(self) -> float:
        return len(self.t0) / self.duration


@dataclass
class _Builder:
    """Accumulates submovements in time (the operator's intended endpoint is start + sum A)."""

    start: np.ndarray
    subs: list[tuple[float, float, np.ndarray]] = field(default_factory=list)
    grips: list[GripperEvent] = field(default_factory=list)

    def intended(self) -> np.ndarray:
        return self.start + sum((a for _, _, a in self.subs), np.zeros(6))

    def add(self, t0: float, duration: float, target: np.ndarray, mask: np.ndarray | None = None) -> float:
        """A submovement from the intended endpoint to `target` (only the dims in `mask`)."""
        amp = np.asarray(target, dtype=np.float64) - self.intended()
        if mask is not None:
            amp = amp * mask
        self.subs.append((t0, max(duration, 0.12), amp))
        return t0 + duration

    def end_time(self) -> float:
        return max((t0 + d for t0, d, _ in self.subs), default=0.0)


POS = np.array([1.0, 1, 1, 0, 0, 0])
ORI = np.array([0.0, 0, 0, 1, 1, 1])


# ---------------------------------------------------------------------------------------------
# Scenes


@dataclass(frozen=True)
class TableObject:
    """An object on the table: position (3,) of its base centre, yaw, height and width (m)."""

    name: str
    position: np.ndarray
    yaw: float
    height: float
    width: float


def sample_layout(rng: np.random.Generator, n: int) -> list[TableObject]:
    """n objects at random, non-overlapping, reachable table positions (z = 0)."""
    objects: list[TableObject] = []
    names = rng.permutation(OBJECT_NAMES)
    while len(objects) < n:
        xy = np.array([rng.uniform(*TABLE_X), rng.uniform(*TABLE_Y)])
        if np.hypot(*xy) > MAX_REACH_XY:
            continue
        if any(np.linalg.norm(xy - o.position[:2]) < MIN_OBJECT_GAP for o in objects):
            continue
        objects.append(
            TableObject(
                name=str(names[len(objects)]),
                position=np.array([xy[0], xy[1], 0.0]),
                yaw=float(rng.uniform(-np.pi, np.pi)),
                height=float(rng.uniform(0.03, 0.12)),
                width=float(rng.uniform(0.025, 0.07)),
            )
        )
    return objects


# ---------------------------------------------------------------------------------------------
# Movement primitives of the operator


def _duration(distance: float, op: OperatorProfile, base: float = 0.7, per_m: float = 2.8) -> float:
    """Duration of a primary submovement over `distance` m (longer for larger moves, Fitts-like)."""
    return (base + per_m * distance) / op.speed


def _grasp_yaw(current_yaw: float, object_yaw: float) -> float:
    """The grasp yaw nearer to the current wrist yaw (a parallel gripper is symmetric under pi)."""
    yaw = (object_yaw - current_yaw + np.pi / 2) % np.pi - np.pi / 2 + current_yaw
    return float(np.clip(yaw, -np.pi / 2 - 0.3, np.pi / 2 + 0.3))


def _tilts(rng: np.random.Generator, op: OperatorProfile, x: float) -> np.ndarray:
    """Small tilts of a top-down grasp; far targets lean the fingertips away from the robot."""
    tilt = rng.normal(0.0, 0.07 * op.wrist, 2)
    tilt[1] -= 0.5 * max(x - 0.5, 0.0)  # tilt about y < 0 points the approach axis forward (+x)
    return np.clip(tilt, -0.4, 0.4)


def _transit(
    b: _Builder, rng: np.random.Generator, op: OperatorProfile, t: float, target: np.ndarray
) -> float:
    """Curved move to `target` through a raised, bowed via-point; returns the primary's end time."""
    p0, p1 = b.intended()[:3], target[:3]
    chord = p1 - p0
    dist = float(np.linalg.norm(chord))
    lateral = np.cross(chord / max(dist, 1e-6), [0.0, 0.0, 1.0])
    via = (p0 + p1) / 2 + [0, 0, rng.uniform(0.02, 0.10) * min(1.0, dist / 0.2)]
    via = via + lateral * rng.normal(0.0, 0.06 * dist)
    turn = _turn_angle(p0, via, p1)
    slow = 1.0 + 0.8 * turn / np.pi  # curvier path -> slower (speed-curvature law)
    d1, d2 = (_duration(float(np.linalg.norm(v)), op) * slow for v in (via - p0, p1 - via))
    # Turning the wrist takes time too: a large yaw change stretches the movement.
    d_rot = (0.3 + 0.9 * float(np.abs(target[3:] - b.intended()[3:]).max())) / op.speed
    d1, d2 = max(d1, 0.5 * d_rot), max(d2, 0.6 * d_rot)
    half = b.intended().copy()
    half[:3] = via
    half[3:] = 0.5 * (b.intended()[3:] + target[3:])
    b.add(t, d1, half)
    t2 = t + rng.uniform(0.45, 0.75) * d1
    error = _endpoint_error(rng, op, dist)
    return b.add(t2, d2, target + error)


def _turn_angle(p0: np.ndarray, via: np.ndarray, p1: np.ndarray) -> float:
    a, c = via - p0, p1 - via
    cos = float(a @ c / max(np.linalg.norm(a) * np.linalg.norm(c), 1e-9))
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def _endpoint_error(rng: np.random.Generator, op: OperatorProfile, dist: float) -> np.ndarray:
    """Where a primary submovement lands relative to its target: (6,) position + angles."""
    err = np.zeros(6)
    err[:3] = rng.normal(0.0, op.accuracy * dist + 0.003, 3)
    err[2] *= 0.5
    err[3:] = rng.normal(0.0, 0.04 * op.wrist, 3)
    return err


def _home_in(
    b: _Builder, rng: np.random.Generator, op: OperatorProfile, t: float, target: np.ndarray, dwell: float
) -> float:
    """Corrective submovements toward `target` at Poisson times (rate op.correction_rate)."""
    t_end = t + dwell
    t += rng.exponential(1.0 / op.correction_rate) * 0.5
    while t < t_end:
        error = target - b.intended()
        step = error * rng.uniform(0.6, 0.95) + np.r_[rng.normal(0, 0.0015, 3), rng.normal(0, 0.01, 3)]
        dist = float(np.linalg.norm(step[:3]))
        b.add(t, rng.uniform(0.28, 0.5) + 2.0 * dist, b.intended() + step)
        t += rng.exponential(1.0 / op.correction_rate) + 0.15
    return max(t_end, t - 0.15)


def _pause(rng: np.random.Generator, op: OperatorProfile, scale: float = 1.0) -> float:
    """A hesitation (s): short for decisive operators, longer and likelier for hesitant ones."""
    if rng.random() > 0.15 + 0.45 * op.hesitancy:
        return 0.0
    return float(rng.uniform(0.1, 0.4) * (0.5 + op.hesitancy) * scale)


def _slow_approach(
    b: _Builder, rng: np.random.Generator, op: OperatorProfile, t: float, target: np.ndarray
) -> tuple[float, float]:
    """Descend to `target`: a main descent, then a slow creep of 1-3 cm onto it.

    Returns (trigger time near the end of the creep, creep end time).
    """
    creep = rng.uniform(0.01, 0.03)
    above = target.copy()
    above[2] += creep
    dist = float(np.linalg.norm(above[:3] - b.intended()[:3]))
    t_main = b.add(t, _duration(dist, op, base=0.7, per_m=5.0), above + _endpoint_error(rng, op, dist) * 0.3)
    t_creep = t_main - rng.uniform(0.1, 0.3) + _pause(rng, op, 0.6)
    d_creep = rng.uniform(0.9, 1.5) / np.sqrt(op.speed)
    t_creep_end = b.add(t_creep, d_creep, target)
    return t_creep + rng.uniform(0.75, 0.95) * d_creep, t_creep_end


def _grip(
    b: _Builder, rng: np.random.Generator, op: OperatorProfile, t: float, close: bool, stop: float
) -> float:
    """Pull or release the trigger at t with a small settling adjustment; returns lift-off time."""
    b.grips.append(GripperEvent(time=t, close=close, stop=stop))
    settle = b.intended() + np.r_[rng.normal(0, 0.003, 2), rng.uniform(0.0, 0.004), rng.normal(0, 0.01, 3)]
    b.add(t + rng.uniform(0.0, 0.2), rng.uniform(0.6, 0.9), settle)
    return t + 0.45 + rng.uniform(0.0, 0.2) + _pause(rng, op)


def _lift(b: _Builder, rng: np.random.Generator, op: OperatorProfile, t: float, height: float) -> float:
    """Slow lift-off straight up by `height`; returns the time the next move may start."""
    up = b.intended().copy()
    up[2] += height
    d = _duration(height, op, base=0.8, per_m=4.0)
    b.add(t, d, up)
    return t + rng.uniform(0.5, 0.8) * d


# ---------------------------------------------------------------------------------------------
# Whole episodes


def _above(p: np.ndarray, dz: float) -> np.ndarray:
    return p + np.array([0.0, 0.0, dz])


def _pose(position: np.ndarray, yaw: float, tilt: np.ndarray) -> np.ndarray:
    return np.r_[position, yaw, tilt]


def _pick(
    b: _Builder, rng: np.random.Generator, op: OperatorProfile, t: float, obj: TableObject
) -> tuple[float, float]:
    """Transit above `obj`, home in, descend slowly, close. Returns (lift time, grasp height)."""
    yaw = _grasp_yaw(float(b.intended()[3]), obj.yaw)
    z_grasp = max(MIN_TCP_Z, obj.height * rng.uniform(0.4, 0.7))
    tilt = _tilts(rng, op, float(obj.position[0]))
    pre = _pose(_above(obj.position, z_grasp + rng.uniform(0.06, 0.15)), yaw, tilt)
    t = _transit(b, rng, op, t, pre)
    t = _home_in(b, rng, op, t - 0.2, pre, rng.uniform(0.3, 1.0) * (0.6 + 0.8 * op.hesitancy))
    grasp = _pose(_above(obj.position, z_grasp), yaw, tilt)
    t_trigger, _ = _slow_approach(b, rng, op, t + _pause(rng, op), grasp)
    stop = float(np.clip(1.0 - obj.width / GRIPPER_STROKE + 0.05, 0.2, 0.95))
    return _grip(b, rng, op, t_trigger, close=True, stop=stop), z_grasp


def _place(
    b: _Builder, rng: np.random.Generator, op: OperatorProfile, t: float, goal: np.ndarray, z_release: float
) -> float:
    """Carry to above `goal`, home in, lower slowly, release, retreat. Returns the end time."""
    yaw = float(b.intended()[3] + rng.normal(0.0, 0.15 * op.wrist))
    tilt = _tilts(rng, op, float(goal[0]))
    pre = _pose(_above(goal, z_release + rng.uniform(0.06, 0.14)), yaw, tilt)
    t = _transit(b, rng, op, t, pre)
    t = _home_in(b, rng, op, t - 0.2, pre, rng.uniform(0.3, 0.9) * (0.6 + 0.8 * op.hesitancy))
    t_release, _ = _slow_approach(b, rng, op, t + _pause(rng, op), _pose(_above(goal, z_release), yaw, tilt))
    t = _grip(b, rng, op, t_release, close=False, stop=0.0)
    return _lift(b, rng, op, t, rng.uniform(0.06, 0.15))


_PLACES = {
    "on the left": np.array([0.0, 0.2, 0.0]),
    "on the right": np.array([0.0, -0.2, 0.0]),
    "in front": np.array([-0.12, 0.0, 0.0]),
    "at the back": np.array([0.12, 0.0, 0.0]),
}


def _goal(
    rng: np.random.Generator, obj: TableObject, others: list[TableObject]
) -> tuple[np.ndarray, str, float]:
    """A goal place for `obj`: a direction, next to another object, or on a container.

    Returns (goal position on the table (3,), the phrase for the instruction, extra height).
    """
    choice = int(rng.integers(3)) if others else 0
    if choice == 0:
        phrase = str(rng.choice(list(_PLACES)))
        goal, extra = obj.position + _PLACES[phrase] + np.r_[rng.normal(0, 0.03, 2), 0.0], 0.0
    elif choice == 1:
        other = others[0]
        side = rng.choice([-1.0, 1.0])
        goal, phrase, extra = (
            other.position + np.array([0.0, side * 0.1, 0.0]),
            f"next to the {other.name}",
            0.0,
        )
    else:
        other = others[0]
        name = str(rng.choice(CONTAINER_NAMES))
        goal, phrase, extra = other.position.copy(), f"on the {name}", other.height * 0.3
    goal[0] = np.clip(goal[0], *TABLE_X)
    goal[1] = np.clip(goal[1], *TABLE_Y)
    r = np.hypot(goal[0], goal[1])
    if r > MAX_REACH_XY:
        goal[:2] *= MAX_REACH_XY / r
    return goal, phrase, extra


def pick_place_script(
    rng: np.random.Generator, op: OperatorProfile, start: np.ndarray, n_moves: int
) -> tuple[_Builder, str]:
    """Pick up and place `n_moves` objects of a random layout; returns the builder and instruction."""
    objects = sample_layout(rng, n_moves + int(rng.integers(1, 3)))
    b = _Builder(start=start.copy())
    t = rng.uniform(0.3, 1.0) * (1.0 + op.hesitancy)
    phrases = []
    for k in range(n_moves):
        obj, others = objects[k], objects[n_moves:]
        goal, phrase, extra = _goal(rng, obj, others)
        t, z_grasp = _pick(b, rng, op, t, obj)
        t = _lift(b, rng, op, t, rng.uniform(0.08, 0.2))
        t = _place(b, rng, op, t, goal, z_grasp + extra + rng.uniform(0.0, 0.02))
        t += _pause(rng, op, 2.0)
        phrases.append((obj.name, phrase))
    if n_moves == 1:
        text = f"pick up the {phrases[0][0]} and place it {phrases[0][1]}"
    else:
        text = " then ".join(f"put the {name} {where}" for name, where in phrases)
    return b, text


def reach_script(rng: np.random.Generator, op: OperatorProfile, start: np.ndarray) -> tuple[_Builder, str]:
    """Reach toward an object (hover above it or touch it), then draw back."""
    objects = sample_layout(rng, int(rng.integers(1, 4)))
    obj = objects[0]
    b = _Builder(start=start.copy())
    t = rng.uniform(0.3, 1.0) * (1.0 + op.hesitancy)
    yaw = _grasp_yaw(float(start[3]), obj.yaw)
    touch = bool(rng.random() < 0.5)
    z = obj.height + (rng.uniform(0.01, 0.03) if touch else rng.uniform(0.06, 0.15))
    target = _pose(_above(obj.position, z), yaw, _tilts(rng, op, float(obj.position[0])))
    t = _transit(b, rng, op, t, target)
    t = _home_in(b, rng, op, t - 0.2, target, rng.uniform(1.0, 2.5) * (0.7 + op.hesitancy))
    back = b.intended().copy()
    back[:3] += [rng.uniform(-0.15, -0.05), rng.normal(0, 0.05), rng.uniform(0.08, 0.2)]
    _transit(b, rng, op, t + _pause(rng, op, 2.0), back)
    verb = "touch" if touch else str(rng.choice(["reach toward", "point at", "hover over"]))
    return b, f"{verb} the {obj.name}"


def episode_script(
    rng: np.random.Generator, op: OperatorProfile, operator_id: int, start: np.ndarray, cfg: OperatorConfig
) -> OperatorScript:
    """One episode of operator `op` starting at command `start` (6,) (the reset pose)."""
    if rng.random() < cfg.pick_place_fraction:
        n_moves = 2 if rng.random() < cfg.double_pick_fraction else 1
        b, text = pick_place_script(rng, op, start, n_moves)
        kind = "pick_place"
    else:
        b, text = reach_script(rng, op, start)
        kind = "reach"
    tail = rng.uniform(0.4, 1.5)
    duration = float(np.clip(b.end_time() + tail, cfg.min_duration, cfg.max_duration))
    t0, d, a = (np.array(x, dtype=np.float64) for x in zip(*b.subs, strict=True))
    return OperatorScript(
        start=start.copy(),
        t0=t0,
        durations=d,
        amplitudes=a.reshape(-1, 6),
        tremor=sample_tremor(rng, op),
        drift=sample_drift(rng, op),
        gripper_events=tuple(g for g in b.grips if g.time < duration),
        duration=duration,
        instruction=text,
        kind=kind,
        operator=operator_id,
    )
