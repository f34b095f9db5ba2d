"""The simulated DROID station: task objects, cameras, rendering and joint-impedance control."""

from datafarm.sim.control import Controller, ImpedanceGains, gripper_position
from datafarm.sim.objects import CATALOG, get_kind
from datafarm.sim.render import CameraRenderer, save_png, station_views, tile
from datafarm.sim.station import (
    CAMERAS,
    EXTERIOR_1,
    EXTERIOR_2,
    WRIST,
    ObjectPlacement,
    Station,
    build_station,
)

__all__ = [
    "CAMERAS",
    "CATALOG",
    "EXTERIOR_1",
    "EXTERIOR_2",
    "WRIST",
    "CameraRenderer",
    "Controller",
    "ImpedanceGains",
    "ObjectPlacement",
    "Station",
    "build_station",
    "get_kind",
    "gripper_position",
    "save_png",
    "station_views",
    "tile",
]
