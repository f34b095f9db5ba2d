"""The simulated station: building, cameras, rendering, resting objects, control, gripper."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from datafarm.errors import InputError
from datafarm.robot import HOME
from datafarm.sim.control import (
    TORQUE_LIMITS,
    Controller,
    ImpedanceGains,
    gripper_ctrl,
    gripper_position,
    impedance_torque,
    joint_gains,
)
from datafarm.sim.render import CameraRenderer, save_png, station_views, tile
from datafarm.sim.station import (
    CAMERAS,
    Station,
    build_station,
    max_finger_opening,
    pad_tip_depth,
)
from datafarm.tasks.objects import CATALOG, ObjectPlacement, get_kind
from datafarm.tasks.scenes import TASKS, sample_scene


@pytest.fixture(scope="module")
def scenes() -> dict[str, Station]:
    return {task: Station(sample_scene(task, 0).objects) for task in TASKS}


@pytest.mark.parametrize("task", TASKS)
def test_station_builds_with_task_objects(task: str) -> None:
    spec = sample_scene(task, 1)
    model = build_station(spec.objects)
    for cam in CAMERAS:
        assert model.camera(cam).id >= 0
    for obj in spec.objects:
        body = model.body(obj.name)
        assert body.jntnum[0] == 1 and model.jnt_type[body.jntadr[0]] == 0  # one free joint
        assert model.body_subtreemass[body.id] == pytest.approx(get_kind(obj.kind).mass, rel=1e-6)
    assert model.vis.quality.shadowsize == 0 and model.vis.quality.offsamples == 0
    assert model.vis.global_.offwidth >= 320 and model.vis.global_.offheight >= 180


def test_renders_three_cameras(scenes: dict[str, Station]) -> None:
    station = scenes["sort"]
    with CameraRenderer(station.model) as renderer:
        images = renderer.render(station.data)
        again = renderer.render(station.data)
    assert set(images) == set(CAMERAS)
    for name, img in images.items():
        assert img.shape == (180, 320, 3) and img.dtype == np.uint8
        assert img.std() > 10.0, f"{name} looks blank"
        np.testing.assert_array_equal(img, again[name])  # deterministic, renderer reused
    views = [images[c].astype(float) for c in CAMERAS]
    assert np.abs(views[0] - views[1]).mean() > 5.0 and np.abs(views[0] - views[2]).mean() > 5.0


def test_exterior_cameras_see_objects_and_robot(scenes: dict[str, Station]) -> None:
    """Every object's colour and the robot's white links show up in both exterior views."""
    station = scenes["sort"]
    with CameraRenderer(station.model) as renderer:
        images = renderer.render(station.data)
    for cam in CAMERAS[:2]:
        img = images[cam].astype(float)
        for obj in station.objects:
            rgb = 255.0 * np.asarray(CATALOG[obj.kind].rgba[:3])
            close = np.linalg.norm(img - rgb, axis=-1) < 60.0
            assert close.sum() >= 10, f"{obj.name} not visible from {cam}"
        assert (img.min(axis=-1) > 200).sum() > 500, f"robot links not visible from {cam}"


def test_wrist_camera_sees_fingers_at_the_bottom(scenes: dict[str, Station]) -> None:
    """The dark 2F-85 fingers fill the bottom corners of the wrist view, the table the middle."""
    station = scenes["plate"]
    with CameraRenderer(station.model, cameras=("wrist_left",)) as renderer:
        img = renderer.render(station.data)["wrist_left"].astype(float)
    dark = img.max(axis=-1) < 60.0
    assert dark[150:, :100].mean() > 0.3 and dark[150:, -100:].mean() > 0.3
    assert dark[:100, :].mean() < 0.05


def test_tile_and_save_png(tmp_path) -> None:
    a = np.zeros((180, 320, 3), dtype=np.uint8)
    b = np.full((180, 320, 3), 100, dtype=np.uint8)
    tiled = tile([a, b, a], gap=4)
    assert tiled.shape == (180, 3 * 320 + 2 * 4, 3)
    assert (tiled[:, 320:324] == 255).all() and (tiled[:, 324:644] == 100).all()
    path = save_png(tiled, tmp_path / "views.png")
    np.testing.assert_array_equal(np.asarray(Image.open(path)), tiled)
    assert [p.name for p in tmp_path.iterdir()] == ["views.png"]  # no temporary left behind
    with pytest.raises(InputError, match="image 1"):
        tile([a, b[:, :, :2]])
    assert save_png(tiled, tmp_path / "new" / "x.png").is_file()  # missing folders are created
    (tmp_path / "a_file").write_text("")
    with pytest.raises(InputError, match="cannot create folder"):
        save_png(tiled, tmp_path / "a_file" / "x.png")


def test_station_views_png(scenes: dict[str, Station], tmp_path) -> None:
    station = scenes["tray"]
    views = station_views(station.model, station.data)
    assert views.shape == (180, 968, 3)


@pytest.mark.parametrize("task", TASKS)
def test_objects_rest_stably(task: str) -> None:
    station = Station(sample_scene(task, 2).objects)
    ctl = Controller(station)
    start = station.object_poses()
    ctl.hold(HOME, 1.0)
    settled = station.object_poses()
    ctl.hold(HOME, 1.0)
    later = station.object_poses()
    for name in station.object_names:
        assert np.linalg.norm(settled[name][:3, 3] - start[name][:3, 3]) < 0.003, f"{name} moved on settling"
        assert np.linalg.norm(later[name][:3, 3] - settled[name][:3, 3]) < 1e-4, f"{name} drifts"
        cos = (np.trace(start[name][:3, :3].T @ later[name][:3, :3]) - 1.0) / 2.0
        assert cos > np.cos(np.radians(2.0)), f"{name} tipped over"
    assert np.abs(station.data.qvel).max() < 1e-2


def test_banana_stays_in_tray() -> None:
    spec = sample_scene("tray", 5)
    station = Station(spec.objects)
    Controller(station).hold(HOME, 1.0)
    T_tray = station.T_world_object("wooden_tray")
    p_tray_banana = (np.linalg.inv(T_tray) @ station.T_world_object("banana"))[:3, 3]
    region = get_kind("wooden_tray").inside  # type: ignore[attr-defined]
    assert region.contains_xy(p_tray_banana[:2])
    assert p_tray_banana[2] == pytest.approx(region.floor_z, abs=0.002)


def test_controller_holds_home_under_gravity() -> None:
    station = Station()
    ctl = Controller(station)
    ctl.hold(HOME, 2.0)
    assert np.abs(station.arm_q() - HOME).max() < 1e-4
    assert np.abs(station.arm_qd()).max() < 1e-3


def test_gravity_compensation_matters() -> None:
    """Without the bias term the same gains let the arm sag: the compensation is doing work."""
    station = Station()
    ctl = Controller(station, ImpedanceGains(kq=(60.0,) * 7, kqd=(5.0,) * 7, kx=(0.0,) * 6, kxd=(0.0,) * 6))
    ctl.hold(HOME, 1.0)
    with_bias = np.abs(station.arm_q() - HOME).max()
    station.reset()
    bias = station.data.qfrc_bias[station.arm_dof]
    assert np.abs(bias).max() > 5.0  # gravity loads the shoulder and elbow at HOME
    sag = np.abs(bias / 60.0).max()
    assert with_bias < 0.01 * sag


def test_move_to_reaches_target() -> None:
    station = Station()
    ctl = Controller(station)
    q1 = HOME + np.array([0.5, 0.3, -0.3, 0.4, 0.5, -0.4, 0.8])
    ctl.move_to(q1, 1.0, settle=0.6)
    assert np.abs(station.arm_q() - q1).max() < 2e-3


def test_impedance_torque_law_and_clipping() -> None:
    gains = ImpedanceGains()
    J = np.random.default_rng(0).normal(size=(6, 7))
    Kp, Kd = joint_gains(J, gains)
    np.testing.assert_allclose(Kp, np.diag(gains.kq) + J.T @ np.diag(gains.kx) @ J, rtol=1e-12)
    np.testing.assert_allclose(Kd, np.diag(gains.kqd) + J.T @ np.diag(gains.kxd) @ J, rtol=1e-12)
    q = np.zeros(7)
    tau = impedance_torque(q, q, q + 0.001, q, np.ones(7), Kp, Kd)
    np.testing.assert_allclose(tau, Kp @ np.full(7, 0.001) + 1.0)
    tau = impedance_torque(q, q, q + 10.0, q, np.zeros(7), np.eye(7) * 100, Kd)
    np.testing.assert_allclose(tau, TORQUE_LIMITS)
    tau = impedance_torque(q, np.full(7, 0.01), q, q, np.zeros(7), Kp, Kd)
    np.testing.assert_allclose(tau, -0.01 * Kd.sum(axis=1))
    tau = impedance_torque(q, q, q - 10.0, q, np.zeros(7), np.eye(7) * 100, Kd)
    np.testing.assert_allclose(tau, -TORQUE_LIMITS)


def test_gripper_command_and_reading() -> None:
    station = Station()
    ctl = Controller(station)
    assert gripper_ctrl(0.0) == 0.0 and gripper_ctrl(1.0) == 255.0 and gripper_ctrl(2.0) == 255.0
    readings = []
    for g in (0.0, 0.5, 1.0, 0.0):
        ctl.set_gripper(g, 0.6, HOME)
        readings.append(gripper_position(station))
    np.testing.assert_allclose(readings, [0.0, 0.5, 1.0, 0.0], atol=0.02)


def test_pad_tip_depth_matches_the_simulated_pads() -> None:
    """pad_tip_depth() agrees with the pads' simulated position at several finger openings."""
    station = Station()
    ctl = Controller(station)
    m, d = station.model, station.data
    pads = [m.geom(n).id for n in ("left_pad1", "right_pad1")]
    corners = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)
    for g in (0.0, 0.3, 0.6, 0.9):
        ctl.set_gripper(g, 0.6, HOME)
        T_tcp = station.T_world_tcp()
        ys, zs = [], []
        for gid in pads:
            pts = d.geom_xpos[gid] + (corners * m.geom_size[gid]) @ d.geom_xmat[gid].reshape(3, 3).T
            local = (pts - T_tcp[:3, 3]) @ T_tcp[:3, :3]  # in the TCP frame
            ys.append(np.abs(local[:, 1]).min())
            zs.append(local[:, 2].max())
        opening = float(sum(ys))
        assert opening <= max_finger_opening() + 1e-3
        assert pad_tip_depth(min(opening, max_finger_opening())) == pytest.approx(max(zs), abs=5e-4)
    assert pad_tip_depth(max_finger_opening()) == pytest.approx(0.0197, abs=5e-4)  # open: shallowest
    assert pad_tip_depth(0.0) - pad_tip_depth(max_finger_opening()) == pytest.approx(0.013, abs=1e-3)


def test_bad_input() -> None:
    with pytest.raises(InputError, match="unknown object kind 'teapot'"):
        ObjectPlacement("teapot", (0.5, 0.0, 0.0))
    with pytest.raises(InputError, match="not unit"):
        ObjectPlacement("plate", (0.5, 0.0, 0.0), (1.0, 1.0, 0.0, 0.0))
    with pytest.raises(InputError, match="duplicate"):
        build_station(
            [ObjectPlacement.on_table("plate", 0.5, 0.0), ObjectPlacement.on_table("plate", 0.6, 0.2)]
        )
    station = Station([ObjectPlacement.on_table("plate", 0.5, 0.0)])
    with pytest.raises(InputError, match="no object 'bowl'"):
        station.T_world_object("bowl")
    with pytest.raises(InputError, match=r"q_d\[3\]"):
        Controller(station).step(np.array([0.0, 0.0, 0.0, np.nan, 0.0, 0.0, 0.0]))
    with pytest.raises(InputError, match="shape"):
        Controller(station).step(np.zeros(6))
    with pytest.raises(InputError, match="kq"):
        ImpedanceGains(kq=(1.0,) * 6)
    with pytest.raises(InputError, match="kx"):
        ImpedanceGains(kx=(-1.0,) * 6)
    with pytest.raises(InputError, match="camera 'front'"):
        CameraRenderer(station.model, cameras=("front",))
    with pytest.raises(InputError, match="opening"):
        pad_tip_depth(0.2)


def test_cli_scene_writes_png(tmp_path) -> None:
    from typer.testing import CliRunner

    from datafarm.cli import app

    out = tmp_path / "tray.png"
    result = CliRunner().invoke(app, ["scene", "--task", "tray", "--seed", "2", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert np.asarray(Image.open(out)).shape == (180, 3 * 320 + 2 * 4, 3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tray.png"]
    bad = CliRunner().invoke(app, ["scene", "--task", "stack", "--out", str(tmp_path / "x.png")])
    assert isinstance(bad.exception, InputError)
    assert not (tmp_path / "x.png").exists()


def test_toys_stay_upright_while_the_arm_holds_home() -> None:
    """Plush toys sit on a flat seat: left alone for 8 s they must not roll over (a capsule
    body alone rests on a line and topples after ~4 s)."""
    spec = sample_scene("plate", 0)
    station = Station(spec.objects)
    toys = [o.name for o in spec.objects if o.name != "plate"]
    z_before = {n: station.data.body(n).xmat.reshape(3, 3)[:, 2].copy() for n in toys}
    Controller(station).hold(np.asarray(HOME), 8.0)
    for name in toys:
        z_after = station.data.body(name).xmat.reshape(3, 3)[:, 2]
        tilt_deg = np.degrees(np.arccos(np.clip(z_after @ z_before[name], -1.0, 1.0)))
        assert tilt_deg < 2.0, f"{name} tilted {tilt_deg:.1f} deg"
