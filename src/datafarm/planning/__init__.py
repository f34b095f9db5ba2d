"""Planning: scene geometry, collision distances of the robot, trajectory optimisation and TAMP."""

from datafarm.planning.collision import collision_cost, in_collision, robot_scene_distance, self_distance
from datafarm.planning.geometry import Kind, Primitives, make_primitives, sphere_distances, table_halfspace

__all__ = [
    "Kind",
    "Primitives",
    "collision_cost",
    "in_collision",
    "make_primitives",
    "robot_scene_distance",
    "self_distance",
    "sphere_distances",
    "table_halfspace",
]
