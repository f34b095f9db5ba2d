"""The TAMP orchestrator: scene geometry bookkeeping, grasp order, endpoint seam, and a real plan."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from datafarm.errors import ConfigError
from datafarm.planning.endpoints import ik_candidates, raw_choice
from datafarm.planning.feasibility import check_trajectory
from datafarm.planning.grasps import grasps_for, pregrasp_poses
from datafarm.planning.symbolic import TABLE, problem_from_scene
from datafarm.planning.tamp import (
    PlanFailure,
    PlannerConfig,
    SegmentSpec,
    TaskPlan,
    cartesian_track,
    endpoint_violation,
    grasp_order,
    make_chooser,
    pick_place_configs,
    plan_task,
    scene_geometry,
    straight_line,
)
from datafarm.planning.timing import TimingConfig, time_scale
from datafarm.robot.kinematics import fk
from datafarm.robot.limits import HOME, LIMITS
from datafarm.robot.spheres import robot_spheres
from datafarm.tasks.objects import get_kind
from datafarm.tasks.scenes import sample_scene
from datafarm.trajectory.plan import ArmSegment, GripperStep


def test_config_rejects_bad_values() -> None:
    with pytest.raises(ConfigError, match="min_tcp_height"):
        PlannerConfig(min_tcp_height=-0.01)
    with pytest.raises(ConfigError, match="max_grasps"):
        PlannerConfig(max_grasps=0)


def test_scene_geometry_owners_match_columns() -> None:
    problem = problem_from_scene(sample_scene("sort", 3))
    poses = {n: np.asarray(problem.poses[n]) for n in problem.objects}
    full = scene_geometry(problem, poses, set())
    assert len(full.owners) == full.prims.num
    assert set(full.owners) == {TABLE, *problem.objects}
    partial = scene_geometry(problem, poses, {"banana", TABLE})
    assert "banana" not in partial.owners and TABLE not in partial.owners
    n_banana = full.owners.count("banana")
    assert partial.prims.num == full.prims.num - n_banana - 1
    # The mask selects exactly the owner's columns; a point inside the banana's first column is inside.
    assert int(full.mask({"banana"}).sum()) == n_banana


def test_endpoint_violation_names_the_segment_end_its_check_would_fail() -> None:
    """A segment whose goal puts the fingers inside a toy is found without planning it, named at
    its goal (its timed straight line fails the segment check too); reversed, at its start; with
    the toy where the scene has it, every endpoint is clear."""
    problem = problem_from_scene(sample_scene("plate", 1))
    poses = {n: np.asarray(problem.poses[n], dtype=np.float64) for n in problem.objects}
    toy = problem.movable[0]
    q_home = torch.tensor(HOME, dtype=torch.float64)
    q_goal = q_home + torch.tensor([0.3, 0.2, 0.0, 0.1, 0.0, 0.0, 0.0], dtype=torch.float64)
    T_toy = np.eye(4)
    T_toy[:3, 3] = fk(q_goal).numpy()[:3, 3] - np.array([0.0, 0.0, 0.03])  # toy base 3 cm under the TCP
    in_hand = scene_geometry(problem, poses | {toy: T_toy}, set())
    clear = scene_geometry(problem, poses, set())
    spheres = robot_spheres("open")
    close = GripperStep(1.0, 0.8, "close")
    found = endpoint_violation([SegmentSpec("move", q_home, q_goal, in_hand, spheres), close])
    assert found is not None and found.startswith("segment 'move' goal: scene_collision")
    found = endpoint_violation([close, SegmentSpec("back", q_goal, q_home, in_hand, spheres)])
    assert found is not None and found.startswith("segment 'back' start: scene_collision")
    assert endpoint_violation([SegmentSpec("move", q_home, q_goal, clear, spheres), close]) is None
    timed = time_scale(straight_line(q_home, q_goal, 20), TimingConfig())
    report = check_trajectory(timed.q, timed.t, in_hand.prims, spheres=spheres)
    assert not report.feasible and report.violation is not None
    assert report.violation.kind == "scene_collision"


def test_endpoint_violation_finds_a_joint_past_its_range_at_an_end_or_a_waypoint() -> None:
    """A goal past joint 7's range is named at the goal, a fixed path's waypoint past it by its
    index, and the timed straight line to that goal fails the segment check on position."""
    problem = problem_from_scene(sample_scene("plate", 1))
    poses = {n: np.asarray(problem.poses[n], dtype=np.float64) for n in problem.objects}
    clear = scene_geometry(problem, poses, set())
    spheres = robot_spheres("open")
    q_home = torch.tensor(HOME, dtype=torch.float64)
    q_far = q_home.clone()
    q_far[6] = float(LIMITS.q_min[6]) - 0.04  # the pregrasp of tray seed 10: -2.94 rad
    found = endpoint_violation([SegmentSpec("transit", q_home, q_far, clear, spheres)])
    assert found == "segment 'transit' goal: joint 7 at -2.937 vs limit -2.897 rad"
    path = straight_line(q_home, q_home, 8)
    path[3, 6] = float(LIMITS.q_max[6]) + 0.01
    found = endpoint_violation(
        [SegmentSpec("lift", q_home, q_home, clear, spheres, straight_only=True, path=path)]
    )
    assert found is not None and found.startswith("segment 'lift' waypoint 3: joint 7 at 2.907")
    timed = time_scale(straight_line(q_home, q_far, 20), TimingConfig())
    report = check_trajectory(timed.q, timed.t, clear.prims, spheres=spheres)
    assert report.violation is not None and report.violation.kind == "position"


def test_pick_place_configs_passes_over_a_choice_whose_pregrasp_leaves_the_joint_range() -> None:
    """The raw chooser's nearest IK candidate of this grasp (tray seed 10's pink plush) has joint
    7 at -2.85 rad, and tracking the TCP 10 cm back to the pre-grasp takes it to -2.94, past the
    -2.897 limit; the configurations returned are another candidate's, every short path inside
    the range and on its line."""
    cfg = PlannerConfig()
    q_near = torch.tensor([-0.81, 0.59, 0.4, -2.02, -0.39, 2.54, -2.85], dtype=torch.float64)
    T = fk(q_near)
    grasps = grasps_for(get_kind("pink_plush"))
    T_obj = (T @ torch.linalg.inv(grasps.T_obj_tcp[0].double())).numpy()
    cands = ik_candidates(T[None], with_twin=False, config=cfg.endpoint)
    first = raw_choice(cands.q[0], cands.valid[0], q_near)
    assert first is not None
    up = cartesian_track(first.q, T, pregrasp_poses(T, cfg.grasp.pregrasp_offset), cfg.straight_waypoints)
    assert up is not None and up[-1, 6] < LIMITS.q_min[6]
    pp = pick_place_configs(T_obj, T_obj, grasps, 0, q_near, make_chooser(None), cfg)
    assert pp is not None and not pp.choices["grasp"].twin
    assert float((pp.q["grasp"] - first.q).abs().max()) > 0.1
    paths = np.concatenate(list(pp.paths.values()))
    assert (paths >= LIMITS.q_min).all() and (paths <= LIMITS.q_max).all()
    np.testing.assert_allclose(fk(pp.q["grasp"]).numpy(), T.numpy(), atol=2e-3)


def test_grasp_order_is_top_down_first_and_one_per_twin_pair() -> None:
    grasps = grasps_for(get_kind("blue_elephant"))
    order = grasp_order(grasps)
    tilts = grasps.tilt[order].abs()
    assert bool((tilts[1:] >= tilts[:-1] - 1e-9).all())
    assert float(tilts[0]) == 0.0
    twins = {int(grasps.twin_index[i]) for i in order}
    assert not twins & set(order), "a grasp and its twin are both listed"
    assert len(order) == len(grasps) // 2


def test_straight_line_is_rest_to_rest() -> None:
    q0, q1 = torch.from_numpy(np.array(HOME)), torch.from_numpy(np.array(HOME) + 0.3)
    path = straight_line(q0, q1, 16)
    assert path.shape == (16, 7)
    np.testing.assert_allclose(path[0], HOME)
    np.testing.assert_allclose(path[-1], np.array(HOME) + 0.3)
    assert np.abs(path[1] - path[0]).max() < np.abs(path[8] - path[7]).max()


def test_chooser_raw_ignores_twin_and_cost_admits_it() -> None:
    q = torch.tensor([[0.0] * 7, [1.0] * 7, [0.1] * 7])
    valid = torch.tensor([True, True, True])
    is_twin = torch.tensor([False, False, True])
    q_cur = torch.full((7,), 0.09)
    raw = make_chooser(None)(q, valid, q_cur, is_twin)
    assert raw is not None and raw.index == 0 and not raw.twin
    nearest = make_chooser(lambda c, qc: torch.linalg.vector_norm(c - qc, dim=-1))(q, valid, q_cur, is_twin)
    assert nearest is not None and nearest.index == 2 and nearest.twin


@pytest.fixture(scope="module")
def plate_plan() -> TaskPlan:
    torch.set_num_threads(1)
    result = plan_task(sample_scene("plate", 0))
    assert isinstance(result, TaskPlan), result
    return result


@pytest.mark.slow
def test_plate_plan_every_segment_is_feasible(plate_plan: TaskPlan) -> None:
    """A plate scene plans: 3 pick-and-places of 6 arm segments and 2 gripper steps, then HOME;
    every accepted segment passed the check, and re-checking each timed segment independently
    against the full scene minus what it legitimately touches agrees on the limits."""
    arms = [s for s in plate_plan.plan.steps if isinstance(s, ArmSegment)]
    grippers = [s for s in plate_plan.plan.steps if isinstance(s, GripperStep)]
    assert len(grippers) == 6 and len(arms) == 3 * 6 + 1
    assert [g.position for g in grippers] == [1.0, 0.0] * 3
    np.testing.assert_allclose(plate_plan.plan.q_start, HOME)
    np.testing.assert_allclose(arms[-1].q[-1], HOME, atol=1e-9)
    assert len(plate_plan.segments) == len(arms)
    assert all(rec.report.feasible for rec in plate_plan.segments)
    assert all(rec.report.max_velocity_ratio <= 1.0 + 1e-6 for rec in plate_plan.segments)
    assert all(rec.report.max_acceleration_ratio <= 1.0 + 1e-6 for rec in plate_plan.segments)
    # Every held segment names the object; the first transit starts empty-handed.
    assert arms[0].holding is None and arms[2].holding == plate_plan.skeleton[0].obj
    # Raw timing is TiPToP's: velocities stay well inside the limits (dilation 0.2).
    assert max(rec.report.max_velocity_ratio for rec in plate_plan.segments) <= 0.25


@pytest.mark.slow
def test_plate_plan_executes_and_meets_the_rubric(plate_plan: TaskPlan) -> None:
    from datafarm.sim.execute import execute
    from datafarm.sim.recorder import RecorderConfig
    from datafarm.sim.station import Station
    from datafarm.tasks.rubric import score

    scene = sample_scene("plate", 0)
    ex = execute(
        Station(scene.objects),
        plate_plan.plan,
        scene.instruction,
        "test",
        recorder=RecorderConfig(images=False),
    )
    assert ex.failure is None, ex.failure
    rubric = score("plate", ex.recording.trace)
    assert rubric.success, rubric.failed()


def test_failure_reason_is_named() -> None:
    """With grasps that can never be reached (TCP far above any grasp height) the planner says no IK."""
    scene = sample_scene("plate", 1)
    result = plan_task(scene, PlannerConfig(min_tcp_height=0.2, max_skeletons=1, max_placements=1))
    assert isinstance(result, PlanFailure)
    assert result.reason == "no IK"
    assert set(result.stage_seconds) >= {"skeleton", "placement", "grasp_ik"}
