"""The MuJoCo simulator: procedural indoor scenes, a TurtleBot 4-sized robot, an expert driver.

The simulator knows nothing of the model: it renders, moves the robot and counts collisions.
Data generation (:mod:`flownav_minimal.sim.sample`) and the closed-loop evaluation both use the
same small interface of :class:`World`::

    world = World(generate_scene(seed=3))     # or World(3): the scene is built from its seed
    image = world.reset(seed=0)               # (96, 96, 3) uint8, robot at a random free pose
    image, pose, collision = world.step(v, w) # v m/s, w rad/s, for world.dt seconds
    depth = world.render_depth()              # (96, 96) float32 metres, on request
    plan = world.top_down_map()               # (H, W, 3) uint8, extent world.map_extent
    world.collision_counts()                  # {"minor": n, "major": m}

Modules:

    scene.py   scenes from a seed (rooms, corridors, obstacles, looks) and occupancy grids
    world.py   the MuJoCo model (the scene baked into one visual mesh), the robot, rendering,
               collision detection and classification, the top-down map, render_fps()
    expert.py  A* on the occupancy grid inflated by the robot radius, a pure-pursuit follower,
               noise injection; goal-directed routes and exploratory wandering
    sample.py  ``python -m flownav_minimal make-sample``: the GNM dataset ``data/sample``
    gl.py      picks the offscreen OpenGL backend: MUJOCO_GL=egl, else osmesa

Names are imported on first use, so that importing this package (for instance to build the
command line) does not load MuJoCo or pick a GL backend.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "CollisionEvent": "world", "Pose": "world", "StepResult": "world", "World": "world",
    "render_fps": "world",
    "Expert": "expert", "ExpertConfig": "expert", "RouteResult": "expert", "plan_path": "expert",
    "OccupancyGrid": "scene", "Scene": "scene", "generate_scene": "scene", "room_scene": "scene",
    "make_sample": "sample",
    "select_gl_backend": "gl",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
