"""Task objects in MuJoCo: each catalog kind (`datafarm.tasks.objects`) as a free body of primitive geoms.

The shapes, masses and frictions are the kinds' own; what is MuJoCo's here is the geom types and
the contact parameters: rigid things (plate, bowls, tray, banana) use a stiff contact, plush toys
a softer, more penetrable one.
"""

from __future__ import annotations

import mujoco
import numpy as np

from datafarm.tasks.objects import ObjectKind, Quat, Vec3

_MJ_GEOM = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
}

# Contact parameters. Rigid things (plate, bowls, tray, banana) use a stiff contact; plush toys a
# softer, more penetrable one (wider solimp width, longer time constant) so they squash a little.
RIGID_SOLREF: tuple[float, float] = (0.008, 1.0)
RIGID_SOLIMP: tuple[float, ...] = (0.95, 0.99, 0.001, 0.5, 2.0)
PLUSH_SOLREF: tuple[float, float] = (0.02, 1.0)
PLUSH_SOLIMP: tuple[float, ...] = (0.8, 0.95, 0.004, 0.5, 2.0)


def add_object(
    spec: mujoco.MjSpec, kind: ObjectKind, name: str, pos: Vec3, quat: Quat = (1.0, 0.0, 0.0, 0.0)
) -> mujoco.MjsBody:
    """Add `kind` as a free body called `name` to `spec` at world pose (pos, quat wxyz).

    Geoms are named `{name}/{i}`; the free joint is `{name}/free`. The object's mass is
    split over its geoms by volume (uniform density), so MuJoCo derives a consistent inertia.
    """
    prims = kind.primitives()
    volumes = np.array([p.volume() for p in prims])
    mat = spec.add_material(name=f"{name}/material", rgba=list(kind.rgba))
    body = spec.worldbody.add_body(name=name, pos=list(pos), quat=list(quat))
    body.add_freejoint(name=f"{name}/free")
    solref = PLUSH_SOLREF if kind.soft else RIGID_SOLREF
    solimp = PLUSH_SOLIMP if kind.soft else RIGID_SOLIMP
    for i, (prim, vol) in enumerate(zip(prims, volumes, strict=True)):
        body.add_geom(
            name=f"{name}/{i}",
            type=_MJ_GEOM[prim.type],
            size=list(prim.size) + [0.0] * (3 - len(prim.size)),
            pos=list(prim.pos),
            quat=list(prim.quat),
            mass=float(kind.mass * vol / volumes.sum()),
            friction=list(kind.friction),
            solref=list(solref),
            solimp=list(solimp),
            condim=4,
            material=mat.name,
        )
    return body
