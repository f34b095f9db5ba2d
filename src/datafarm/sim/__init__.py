"""The simulated DROID station: task objects as MuJoCo bodies, cameras, rendering, impedance control."""

from datafarm.sim.control import Controller, ImpedanceGains, gripper_position
from datafarm.sim.render import CameraRenderer, save_png, station_views, tile
from datafarm.sim.station import (
    CAMERAS,
    EXTERIOR_1,
    EXTERIOR_2,
    WRIST,
    Station,
    build_station,
)

__all__ = [
    "CAMERAS",
    "EXTERIOR_1",
    "EXTERIOR_2",
    "WRIST",
    "CameraRenderer",
    "Controller",
    "ImpedanceGains",
    "Station",
    "build_station",
    "gripper_position",
    "save_png",
    "station_views",
    "tile",
]
