"""Raw timing: limit-saturating uniform time steps, dilation, control-rate sampling, TimedTrajectory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from datafarm.errors import ConfigError, InputError
from datafarm.planning.timing import (
    TIPTOP_TIME_DILATION,
    TimedTrajectory,
    TimingConfig,
    limit_ratios,
    min_jerk_profile,
    min_uniform_dt,
    time_scale,
    waypoint_dt,
)
from datafarm.robot import HOME, LIMITS


def quintic_path(delta: np.ndarray, n: int = 32) -> np.ndarray:
    """A rest-to-rest quintic from HOME to HOME + delta (7,) at n uniform samples: (n, 7)."""
    u = np.linspace(0.0, 1.0, n)[:, None]
    return np.asarray(HOME) + (10 * u**3 - 15 * u**4 + 6 * u**5) * delta


@pytest.fixture
def path() -> np.ndarray:
    return quintic_path(np.array([1.2, -0.4, 0.6, 0.5, -0.8, 0.3, 1.0]))


def test_min_uniform_dt_saturates_the_binding_limit(path: np.ndarray) -> None:
    dt = min_uniform_dt(path)
    r = limit_ratios(path, dt)
    assert r.binding == pytest.approx(1.0, rel=1e-9)
    assert max(r.velocity, r.acceleration, r.jerk) <= 1.0 + 1e-9
    # a 10% shorter step breaks a limit, a longer one does not
    assert limit_ratios(path, 0.9 * dt).binding > 1.0
    assert limit_ratios(path, 1.1 * dt).binding < 1.0


@pytest.mark.parametrize("f", [1.0, 0.5, TIPTOP_TIME_DILATION])
def test_time_scale_max_ratio_is_the_dilation_factor(path: np.ndarray, f: float) -> None:
    cfg = TimingConfig(time_dilation_factor=f)
    r = limit_ratios(path, waypoint_dt(path, cfg))
    # exact up to rounding the duration to whole control steps
    assert r.binding <= f * (1 + 1e-9)
    assert r.binding == pytest.approx(f, rel=0.02)
    assert r.velocity <= f + 1e-9 and r.acceleration <= f**2 + 1e-9 and r.jerk <= f**3 + 1e-9


def test_dilation_slows_the_motion_down(path: np.ndarray) -> None:
    fast = time_scale(path, TimingConfig(time_dilation_factor=1.0))
    slow = time_scale(path, TimingConfig(time_dilation_factor=0.5))
    slower = time_scale(path, TimingConfig())  # TiPToP's 0.2
    assert slow.duration == pytest.approx(2 * fast.duration, abs=0.02)
    assert slower.duration == pytest.approx(5 * fast.duration, abs=0.05)
    v_fast = np.abs(np.diff(fast.q, axis=0)).max() / 0.01
    v_slower = np.abs(np.diff(slower.q, axis=0)).max() / 0.01
    assert v_slower == pytest.approx(0.2 * v_fast, rel=0.05)


def test_time_scale_output_at_control_rate_from_rest(path: np.ndarray) -> None:
    traj = time_scale(path)
    assert np.allclose(np.diff(traj.t), 0.01)
    assert traj.t[0] == 0.0
    assert np.array_equal(traj.q[0], path[0]) and np.array_equal(traj.q[-1], path[-1])
    assert np.abs(traj.velocity(np.array([0.0, traj.t[-1]]))).max() < 1e-9
    # the control-rate samples stay well inside the limits (factor 0.2)
    v = np.diff(traj.q, axis=0) / 0.01
    a = np.diff(v, axis=0) / 0.01
    assert (np.abs(v) / LIMITS.v_max).max() < 0.25
    assert (np.abs(a) / LIMITS.a_max).max() < 0.25**2


def test_time_scale_limit_scales_and_constant_path(path: np.ndarray) -> None:
    full = time_scale(path, TimingConfig(time_dilation_factor=1.0))
    half_v = time_scale(path, TimingConfig(time_dilation_factor=1.0, velocity_scale=0.5))
    assert half_v.duration >= full.duration - 1e-9
    still = time_scale(np.repeat(np.asarray(HOME)[None], 5, axis=0))
    assert len(still.t) == 2 and still.duration == pytest.approx(0.01)


def test_min_jerk_profile_respaces_a_polyline() -> None:
    poly = np.stack([np.asarray(HOME) + k * np.array([0.1, 0, 0, 0, 0, 0, 0]) for k in range(11)])
    q = min_jerk_profile(poly)
    step = np.abs(np.diff(q[:, 0]))
    assert step[0] < step[len(step) // 2] and step[-1] < step[len(step) // 2]
    assert np.allclose(q[[0, -1]], poly[[0, -1]])
    timed = time_scale(poly, TimingConfig(time_dilation_factor=1.0), profile="min_jerk")
    assert np.allclose(timed.q[[0, -1]], poly[[0, -1]])
    with pytest.raises(InputError, match="profile"):
        time_scale(poly, profile="fast")  # type: ignore[arg-type]


def test_timed_trajectory_sampling() -> None:
    t = np.array([0.0, 0.5, 1.0, 2.0])
    q = np.outer(np.array([0.0, 1.0, 1.5, 1.0]), np.ones(7))
    traj = TimedTrajectory(t, q)
    assert np.allclose(traj.sample(t), q)  # the cubic passes through the samples
    assert np.allclose(traj.sample(np.array([0.25]), "linear"), 0.5)
    assert np.allclose(traj.sample(np.array([-1.0, 5.0]), "linear"), q[[0, -1]])  # clamped
    res = traj.resampled(0.3, "linear")
    assert np.allclose(np.diff(res.t)[:-1], 0.3) and res.t[-1] == 2.0
    assert math.isclose(traj.duration, 2.0)
    with pytest.raises(InputError, match="strictly increasing"):
        TimedTrajectory(np.array([0.0, 1.0, 1.0]), np.zeros((3, 7)))
    with pytest.raises(InputError):
        TimedTrajectory(np.array([0.0, 1.0]), np.zeros((2, 6)))
    with pytest.raises(InputError):
        traj.sample(0.5, "quadratic")  # type: ignore[arg-type]


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="time_dilation_factor"):
        TimingConfig(time_dilation_factor=0.0)
    with pytest.raises(ConfigError, match="control_dt"):
        TimingConfig(control_dt=-1.0)
    with pytest.raises(InputError):
        limit_ratios(np.zeros((1, 7)), 0.1)
