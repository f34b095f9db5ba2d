"""Episode data model: structure checks, validation reasons and messages, resampling, ReadReport."""

from __future__ import annotations

import numpy as np
import pytest

from datafarm.errors import DataError, InputError
from datafarm.reference.episode import (
    REASONS,
    Episode,
    Problem,
    ReadReport,
    episode_problem,
    resample,
    validate_episode,
)
from datafarm.robot.limits import LIMITS
from tests.reference.fixtures import make_episode


def _episode(rng: np.random.Generator, n_frames: int = 40, fps: float = 15.0, **changes: object) -> Episode:
    raw = make_episode(rng, 3, n_frames, fps)
    fields: dict[str, object] = dict(
        joint_position=raw.joint_position,
        gripper_position=raw.gripper_position,
        timestamp=raw.timestamp,
        instruction=raw.task,
        source="synthetic:ep000003",
        cartesian_position=raw.cartesian_position,
        actions=raw.actions,
    )
    fields.update(changes)
    return Episode(**fields)  # type: ignore[arg-type]


def test_episode_arrays_are_float64_read_only_copies(rng: np.random.Generator) -> None:
    q = make_episode(rng, 0).joint_position.astype(np.float32)
    ep = _episode(rng, joint_position=q)
    assert ep.joint_position.dtype == np.float64
    assert not ep.joint_position.flags.writeable
    q[0, 0] = 99.0  # the caller's buffer is not shared
    assert ep.joint_position[0, 0] != 99.0
    assert ep.num_frames == 40
    assert ep.duration == pytest.approx(39 / 15)


def test_episode_structure_errors_name_the_field(rng: np.random.Generator) -> None:
    with pytest.raises(InputError, match="'gripper_position' has 39 frames"):
        _episode(rng, gripper_position=np.zeros(39))
    with pytest.raises(InputError, match="'timestamp' must have 1 dims"):
        _episode(rng, timestamp=np.zeros((40, 1)))
    with pytest.raises(InputError, match="cartesian_position"):
        _episode(rng, cartesian_position=np.zeros((40, 7)))


def test_valid_episode_passes(rng: np.random.Generator) -> None:
    ep = _episode(rng)
    assert episode_problem(ep) is None
    assert validate_episode(ep, LIMITS, 15.0) is ep


def _bad_variants(rng: np.random.Generator) -> dict[str, tuple[Episode, str]]:
    """reason -> (an episode with exactly that problem, the field the message must name)."""
    good = _episode(rng)
    q_nan = good.joint_position.copy()
    q_nan[5, 2] = np.nan
    q_out = good.joint_position.copy()
    q_out[7, 3] = LIMITS.q_max[3] + 0.1
    t_dup = good.timestamp.copy()
    t_dup[10] = t_dup[9]
    g_bad = good.gripper_position.copy()
    g_bad[4] = 1.3
    return {
        "non_finite": (_episode(rng, joint_position=q_nan), "joint_position"),
        "joint_count": (_episode(rng, joint_position=good.joint_position[:, :6]), "joint_position"),
        "timestamps_not_increasing": (_episode(rng, timestamp=t_dup), "timestamp"),
        "wrong_fps": (_episode(rng, timestamp=good.timestamp * 0.5), "timestamp"),
        "too_short": (_episode(rng, n_frames=25), "timestamp"),
        "joint_limits": (_episode(rng, joint_position=q_out), "joint_position"),
        "gripper_range": (_episode(rng, gripper_position=g_bad), "gripper_position"),
    }


def test_every_reason_is_detected_and_named(rng: np.random.Generator) -> None:
    variants = _bad_variants(rng)
    assert set(variants) == set(REASONS)
    for reason, (ep, field_name) in variants.items():
        problem = episode_problem(ep, LIMITS, 15.0)
        assert problem is not None and problem.reason == reason, reason
        with pytest.raises(DataError) as info:
            validate_episode(ep, LIMITS, 15.0, where="data/chunk-000/file-007.parquet")
        message = str(info.value)
        assert "\n" not in message
        assert "data/chunk-000/file-007.parquet" in message
        assert "synthetic:ep000003" in message
        assert repr(field_name) in message
        assert f"[{reason}]" in message


def test_messages_locate_the_bad_value(rng: np.random.Generator) -> None:
    variants = _bad_variants(rng)
    assert "joint 4 at frame 7" in str(episode_problem(variants["joint_limits"][0]))
    assert "frame 5" in episode_problem(variants["non_finite"][0]).message  # type: ignore[union-attr]
    assert (
        "duplicate timestamp at frame 10"
        in episode_problem(  # type: ignore[union-attr]
            variants["timestamps_not_increasing"][0]
        ).message
    )
    assert "30 Hz" in episode_problem(variants["wrong_fps"][0]).message  # type: ignore[union-attr]


def test_limit_tolerance_and_decreasing_timestamps(rng: np.random.Generator) -> None:
    good = _episode(rng)
    q = good.joint_position.copy()
    q[3, 5] = LIMITS.q_min[5] - 0.01  # inside the 0.02 rad tolerance
    assert episode_problem(_episode(rng, joint_position=q)) is None
    assert episode_problem(_episode(rng, joint_position=q), limit_tol=0.0).reason == "joint_limits"  # type: ignore[union-attr]
    t = good.timestamp.copy()
    t[20] = t[18]
    problem = episode_problem(_episode(rng, timestamp=t))
    assert problem is not None and "decreasing timestamp at frame 20" in problem.message


def test_fps_tolerance(rng: np.random.Generator) -> None:
    good = _episode(rng, n_frames=60)
    slightly_off = good.timestamp * 1.03  # 14.6 Hz: within 5 %
    assert episode_problem(_episode(rng, n_frames=60, timestamp=slightly_off), fps=15.0) is None
    assert episode_problem(good, fps=30.0).reason == "wrong_fps"  # type: ignore[union-attr]
    assert episode_problem(good, fps=15.0, min_duration=5.0).reason == "too_short"  # type: ignore[union-attr]


def test_resample_30hz_to_15hz_keeps_every_other_frame(rng: np.random.Generator) -> None:
    ep30 = _episode(rng, n_frames=61, fps=30.0)
    assert episode_problem(ep30, fps=30.0) is None
    ep15 = resample(ep30, 15.0)
    assert ep15.num_frames == 31
    np.testing.assert_allclose(ep15.timestamp, np.arange(31) / 15.0, atol=1e-12)
    np.testing.assert_allclose(ep15.joint_position, ep30.joint_position[::2], atol=1e-12)
    np.testing.assert_allclose(ep15.gripper_position, ep30.gripper_position[::2], atol=1e-12)
    np.testing.assert_allclose(ep15.actions, ep30.actions[::2], atol=1e-12)  # type: ignore[arg-type]
    np.testing.assert_allclose(ep15.cartesian_position, ep30.cartesian_position[::2], atol=1e-9)  # type: ignore[arg-type]
    assert ep15.source == ep30.source and ep15.instruction == ep30.instruction
    assert episode_problem(ep15, fps=15.0) is None


def test_resample_is_linear_between_frames() -> None:
    t = np.array([0.0, 0.1, 0.25, 0.4])
    q = np.outer(t, np.arange(1, 8)) + 0.1 * np.arange(7)  # linear in t per joint
    ep = Episode(joint_position=q, gripper_position=t / 0.4, timestamp=t + 2.0, source="x")
    out = resample(ep, fs=20.0)
    t_new = 2.0 + np.arange(9) / 20.0  # 0 .. 0.4 s
    np.testing.assert_allclose(out.timestamp, t_new)
    np.testing.assert_allclose(
        out.joint_position, np.outer(t_new - 2.0, np.arange(1, 8)) + 0.1 * np.arange(7)
    )
    np.testing.assert_allclose(out.gripper_position, (t_new - 2.0) / 0.4)
    assert out.cartesian_position is None and out.actions is None


def test_resample_interpolates_yaw_across_pi() -> None:
    t = np.array([0.0, 1.0])
    cart = np.zeros((2, 6))
    cart[:, 5] = [np.pi - 0.1, -np.pi + 0.1]  # +0.2 rad the short way round
    ep = Episode(np.zeros((2, 7)), np.zeros(2), t, source="x", cartesian_position=cart)
    mid = resample(ep, fs=2.0).cartesian_position[1, 5]  # type: ignore[index]
    assert abs(abs(mid) - np.pi) < 1e-9  # halfway is at +-pi, not at 0


def test_resample_rejects_bad_timestamps() -> None:
    ep = Episode(np.zeros((3, 7)), np.zeros(3), np.array([0.0, 0.1, 0.1]), source="x")
    with pytest.raises(InputError, match="strictly increasing"):
        resample(ep)
    with pytest.raises(InputError, match="fs must be positive"):
        resample(ep, fs=0.0)


def test_read_report_counts_by_reason() -> None:
    report = ReadReport()
    ep = Episode(np.zeros((4, 7)), np.zeros(4), np.arange(4) / 15.0, source="a")
    report.keep(ep)
    report.skip("b", Problem("too_short", "m1"), "file: episode 'b': m1")
    report.skip("c", Problem("too_short", "m2"), "file: episode 'c': m2")
    report.skip("d", Problem("wrong_fps", "m3"), "file: episode 'd': m3")
    assert report.episodes == 1 and report.frames == 4 and report.num_skipped == 3
    assert dict(report.counts) == {"too_short": 2, "wrong_fps": 1}
    assert report.skipped == [("b", "too_short"), ("c", "too_short"), ("d", "wrong_fps")]
    assert str(report) == "read 1 episodes (4 frames); skipped 3: too_short 2, wrong_fps 1"
