"""The MuJoCo world: a generated scene, the robot in it, its camera and its collisions.

The robot is a TurtleBot 4-sized differential-drive cylinder (0.34 m across) with a forward
wide-angle camera at 0.3 m height. Its motion is integrated kinematically here (exact unicycle
arcs, :func:`unicycle`); MuJoCo renders the camera and finds contacts (``mj_collision``).
Nothing moves through an obstacle: a sub-step that would overlap one is rejected, the robot
slides along the obstacle where it can and otherwise stays where it was, and the contact is
recorded as a collision event.

Collision classification. An *event* runs from the first blocked sub-step until the robot has
moved free of contact for ``RECOVER_TIME_S`` (1 s):

==============  ================================================================================
major, frontal  a blocked step whose contact lies within +-``FRONTAL_HALF_ANGLE`` (30 deg) of
                the heading while the commanded forward speed is at least ``FRONTAL_SPEED``
                (0.15 m/s): a crash
major, stuck    more than ``STUCK_TIME_S`` (10 s) of sim time in the event spent blocked and
                making less than half the commanded progress
minor           every other event: a contact the robot recovered from
==============  ================================================================================

Rendering speed. llvmpipe (the software OpenGL of EGL / OSMesa without a GPU) pays about 20 us
per drawn geom, so the scene is not drawn as its ~100 boxes and cylinders. Instead every static
surface is baked into one textured mesh (all materials packed into one texture atlas) plus one
mesh for the glass: two draw calls per frame. The primitive geoms are still in the model, for
contacts only, in geom group 3, which the camera does not draw (the robot's body is there too).
Shadows and multisampling are off (``<quality shadowsize="0" offsamples="0"/>``), a headlight
gives even light, and one renderer is reused for every frame.
"""

from __future__ import annotations

import atexit
import math
import time
import weakref
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from .gl import select_gl_backend

select_gl_backend()  # MuJoCo reads MUJOCO_GL when it is first imported

import mujoco  # noqa: E402

from .scene import (  # noqa: E402
    GLASS_RGBA,
    GRID_RESOLUTION,
    ROBOT_BOTTOM,
    ROBOT_RADIUS,
    ROBOT_TOP,
    TEXTURE_PX,
    Material,
    OccupancyGrid,
    Part,
    Scene,
    footprint,
    generate_scene,
)

# ---- robot (TurtleBot 4 sized) -----------------------------------------------------------------
CAMERA_HEIGHT = 0.30  # m above the floor
CAMERA_FORWARD = 0.12  # m ahead of the robot centre (inside the body, which the camera never sees)
CAMERA_FOVY = 90.0  # degrees; square images, so also the horizontal field of view (wide angle)
IMAGE_SIZE = 96  # pixels, width = height
MAX_V = 0.46  # m/s, the TurtleBot 4's top speed; commands are clipped to +-MAX_V
MAX_W = 1.9  # rad/s; commands are clipped to +-MAX_W
CONTROL_DT = 0.05  # s of sim time per step() by default (20 Hz control)
SUBSTEP_TRANSLATION = 0.02  # m; sub-steps are short enough to never tunnel through a thin leg
SUBSTEP_ROTATION = 0.1  # rad

# ---- collision classification ----------------------------------------------------------------
FRONTAL_HALF_ANGLE = math.radians(30.0)  # contact within this of the heading is frontal
FRONTAL_SPEED = 0.15  # m/s; a frontal contact at this commanded speed or more is a crash (major)
STUCK_TIME_S = 10.0  # s blocked within one event makes it major
RECOVER_TIME_S = 1.0  # s free of contact that ends an event
SLIDE_PUSH_OUT = 0.002  # m; a slide that overlaps by at most this is pushed back out

HIDDEN_GROUP = 3  # geom group of the contact-only geoms and the robot body; never drawn
_ATLAS_COLUMNS = 16  # textures per atlas row
_CYLINDER_SIDES = 12


# ================================================================================================
# Visual meshes
# ================================================================================================


class _Atlas:
    """Packs one TEXTURE_PX square texture per material (or flat colour) into one image."""

    def __init__(self) -> None:
        self.tiles: list[np.ndarray] = []
        self.index: dict[object, int] = {}

    def add(self, key: object, tile: np.ndarray) -> int:
        if key not in self.index:
            self.index[key] = len(self.tiles)
            self.tiles.append(tile)
        return self.index[key]

    def image(self) -> np.ndarray:
        """(rows * TEXTURE_PX, _ATLAS_COLUMNS * TEXTURE_PX, 3) uint8."""
        rows = max(1, math.ceil(len(self.tiles) / _ATLAS_COLUMNS))
        img = np.zeros((rows * TEXTURE_PX, _ATLAS_COLUMNS * TEXTURE_PX, 3), np.uint8)
        for k, tile in enumerate(self.tiles):
            r, c = divmod(k, _ATLAS_COLUMNS)
            img[r * TEXTURE_PX:(r + 1) * TEXTURE_PX, c * TEXTURE_PX:(c + 1) * TEXTURE_PX] = tile
        return img

    def uv(self, tile: int, fu: np.ndarray, fv: np.ndarray) -> np.ndarray:
        """Atlas texture coordinates of the fractions (fu, fv) in [0, 1] of a tile, kept one
        texel inside its border so that filtering does not mix in the neighbours."""
        rows = max(1, math.ceil(len(self.tiles) / _ATLAS_COLUMNS))
        r, c = divmod(tile, _ATLAS_COLUMNS)
        inner = (TEXTURE_PX - 2) / TEXTURE_PX
        u = (c + (1 / TEXTURE_PX) + np.asarray(fu) * inner) / _ATLAS_COLUMNS
        v = (r + (1 / TEXTURE_PX) + np.asarray(fv) * inner) / rows
        return np.stack([u, v], axis=-1)


class _Mesh:
    """Triangles with per-vertex normals and atlas texture coordinates, built face by face."""

    def __init__(self) -> None:
        self.vertices: list[np.ndarray] = []  # (4, 3) per quad
        self.normals: list[np.ndarray] = []
        self.uv: list[tuple[int, np.ndarray, np.ndarray]] = []  # (tile, fu (4,), fv (4,))

    def quad(self, origin, a, b, tile: int, period: float | None) -> None:
        """The rectangle origin + s a + t b (s, t in [0, 1]) facing a x b.

        ``period`` None maps the tile once onto the face; a number repeats it every ``period``
        metres, aligned to the scene frame (the face is cut where the pattern repeats, since an
        atlas tile cannot wrap). 0 uses the tile's centre only (a flat colour).
        """
        origin, a, b = (np.asarray(x, float) for x in (origin, a, b))
        normal = np.cross(a, b)
        normal /= np.linalg.norm(normal)
        la, lb = np.linalg.norm(a), np.linalg.norm(b)
        if not period:
            cuts_a, cuts_b = [0.0, 1.0], [0.0, 1.0]
            s0 = t0 = 0.0
        else:
            s0, t0 = origin @ (a / la) / period, origin @ (b / lb) / period  # in periods
            cuts_a = _cuts(s0, la / period)
            cuts_b = _cuts(t0, lb / period)
        for sa, ea in zip(cuts_a[:-1], cuts_a[1:]):
            for sb, eb in zip(cuts_b[:-1], cuts_b[1:]):
                corners = [(sa, sb), (ea, sb), (ea, eb), (sa, eb)]
                self.vertices.append(np.array([origin + s * a + t * b for s, t in corners]))
                self.normals.append(np.repeat(normal[None], 4, axis=0))
                if period is None:
                    fu = np.array([sa, ea, ea, sa])
                    fv = np.array([sb, sb, eb, eb])
                elif period == 0:
                    fu = fv = np.full(4, 0.5)
                else:  # position inside the current repeat of the pattern
                    ka = math.floor(s0 + (sa + ea) / 2 * la / period)
                    kb = math.floor(t0 + (sb + eb) / 2 * lb / period)
                    fu = np.array([sa, ea, ea, sa]) * la / period + s0 - ka
                    fv = np.array([sb, sb, eb, eb]) * lb / period + t0 - kb
                self.uv.append((tile, np.clip(fu, 0, 1), np.clip(fv, 0, 1)))

    def box(self, part: Part, tile: int, period: float | None, faces: str = "xXyYzZ") -> None:
        """Faces of a box part: x / X are the -x / +x faces in its own frame, and so on."""
        c = np.array(part.pos, float)
        cy, sy = math.cos(part.yaw), math.sin(part.yaw)
        ex, ey, ez = np.array([cy, sy, 0.0]), np.array([-sy, cy, 0.0]), np.array([0.0, 0.0, 1.0])
        hx, hy, hz = part.size
        X, Y, Z = 2 * hx * ex, 2 * hy * ey, 2 * hz * ez
        if "X" in faces:
            self.quad(c + hx * ex - hy * ey - hz * ez, Y, Z, tile, period)
        if "x" in faces:
            self.quad(c - hx * ex + hy * ey - hz * ez, -Y, Z, tile, period)
        if "Y" in faces:
            self.quad(c + hy * ey + hx * ex - hz * ez, -X, Z, tile, period)
        if "y" in faces:
            self.quad(c - hy * ey - hx * ex - hz * ez, X, Z, tile, period)
        if "Z" in faces:
            self.quad(c + hz * ez - hx * ex - hy * ey, X, Y, tile, period)
        if "z" in faces:
            self.quad(c - hz * ez - hx * ex - hy * ey, Y, X, tile, period)

    def cylinder(self, part: Part, tile: int) -> None:
        """Side quads (smooth normals) and a top cap of an upright cylinder, in a flat colour."""
        (x, y, z), (r, hz) = part.pos, part.size
        angles = np.linspace(0, 2 * np.pi, _CYLINDER_SIDES + 1)
        ring = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        centre = np.array([x, y, z])
        flat = (tile, np.full(4, 0.5), np.full(4, 0.5))
        for k in range(_CYLINDER_SIDES):
            n0, n1 = ring[k], ring[k + 1]
            lo0, lo1 = centre + r * n0 - [0, 0, hz], centre + r * n1 - [0, 0, hz]
            self.vertices.append(np.array([lo0, lo1, lo1 + [0, 0, 2 * hz], lo0 + [0, 0, 2 * hz]]))
            self.normals.append(np.array([n0, n1, n1, n0]))
            self.uv.append(flat)
            top = centre + [0, 0, hz]  # the cap as a degenerate quad (a triangle) per side
            self.vertices.append(np.array([top, top + r * n0, top + r * n1, top]))
            self.normals.append(np.repeat([[0.0, 0.0, 1.0]], 4, axis=0))
            self.uv.append(flat)

    def mjcf(self, name: str, atlas: _Atlas) -> str:
        """A <mesh> element with explicit normals and texture coordinates."""
        vertices = np.concatenate(self.vertices)
        normals = np.concatenate(self.normals)
        uv = np.concatenate([atlas.uv(tile, fu, fv) for tile, fu, fv in self.uv])
        first = 4 * np.arange(len(self.vertices))[:, None]
        faces = np.concatenate([first + [0, 1, 2], first + [0, 2, 3]], axis=1).reshape(-1, 3)
        return (f'<mesh name="{name}" inertia="shell" vertex="{_f(vertices.ravel())}" '
                f'normal="{_f(normals.ravel())}" texcoord="{_f(uv.ravel())}" '
                f'face="{" ".join(map(str, faces.ravel()))}"/>')


def _cuts(start: float, length: float) -> list[float]:
    """Fractions of [0, 1] at which start + f * length crosses an integer, plus 0 and 1."""
    first, last = math.floor(start) + 1, math.ceil(start + length) - 1
    inner = [(k - start) / length for k in range(first, last + 1)]
    return [0.0] + [f for f in inner if 1e-6 < f < 1 - 1e-6] + [1.0]


def _flat_tile(rgb) -> np.ndarray:
    colour = np.round(np.clip(np.asarray(rgb[:3], float), 0, 1) * 255).astype(np.uint8)
    return np.broadcast_to(colour, (TEXTURE_PX, TEXTURE_PX, 3)).copy()


def build_visuals(scene: Scene) -> tuple[np.ndarray, _Mesh, _Mesh, _Atlas]:
    """Bake every drawn surface of a scene: (atlas image, opaque mesh, glass mesh, atlas)."""
    atlas = _Atlas()
    materials: dict[str, Material] = {m.name: m for m in scene.materials()}
    opaque, glass = _Mesh(), _Mesh()
    for part in scene.parts:
        cat = part.category
        if part.material is not None:
            m = materials[part.material]
            tile = atlas.add(m.name, m.texture())
        else:
            tile = atlas.add(tuple(part.rgba[:3]), _flat_tile(part.rgba))
        if cat == "glass":
            glass.box(part, tile, 0)
        elif cat == "floor":
            opaque.box(part, tile, m.period, faces="Z")
        elif cat == "ceiling":
            opaque.box(part, tile, 0, faces="z")
        elif cat in ("wall", "chamfer"):
            opaque.box(part, tile, m.period, faces="xXyY")
        elif cat == "poster":
            opaque.box(part, tile, None, faces="xXyY")
        elif part.shape == "cylinder":
            opaque.cylinder(part, tile)
        else:
            on_floor = part.z_range()[0] <= 1e-3
            opaque.box(part, tile, 0, faces="xXyYZ" if on_floor else "xXyYzZ")
    return atlas.image(), opaque, glass, atlas


# ================================================================================================
# The MuJoCo model
# ================================================================================================


def _f(values) -> str:
    return " ".join(f"{float(v):.5g}" for v in values)


def scene_xml(scene: Scene, image_size: int = IMAGE_SIZE) -> tuple[str, np.ndarray]:
    """The MJCF of a scene with the robot, and the texture atlas to copy into the model.

    The robot has three joints (x, y, yaw) set directly (no dynamics); its body and the scene's
    contact geoms are in ``HIDDEN_GROUP``. The atlas is declared as a blank texture of the right
    size; :class:`World` fills in its texels after compiling, so no image file is needed.
    """
    atlas_img, opaque, glass, atlas = build_visuals(scene)
    meshes = [opaque.mjcf("scene_visual", atlas)]
    visuals = ['<geom name="visual_scene" type="mesh" mesh="scene_visual" material="atlas" '
               'contype="0" conaffinity="0"/>']
    if glass.vertices:
        meshes.append(glass.mjcf("glass_visual", atlas))
        visuals.append(f'<geom name="visual_glass" type="mesh" mesh="glass_visual" '
                       f'rgba="{_f(GLASS_RGBA)}" contype="0" conaffinity="0"/>')
    contacts = []
    for k, p in enumerate(scene.parts):
        if p.blocks_robot():
            contacts.append(
                f'<geom name="{p.category}_{k}" type="{p.shape}" pos="{_f(p.pos)}" '
                f'size="{_f(p.size)}" euler="0 0 {p.yaw:.6g}" group="{HIDDEN_GROUP}" '
                f'contype="1" conaffinity="0"/>'
            )
    extent = max(scene.size)
    w, h = scene.size
    tex_h, tex_w = atlas_img.shape[:2]
    nl = "\n    "
    xml = f"""<mujoco model="flownav_scene_{scene.seed}">
  <compiler angle="radian"/>
  <statistic extent="{extent:.4g}" center="{w / 2:.4g} {h / 2:.4g} 0.5"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{max(image_size, 64)}" offheight="{max(image_size, 64)}"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.4 0.4 0.4" specular="0 0 0"/>
    <map znear="{0.02 / extent:.4g}" zfar="{30.0 / extent:.4g}"/>
  </visual>
  <asset>
    <texture name="atlas" type="2d" builtin="flat" rgb1="1 1 1" width="{tex_w}" height="{tex_h}"/>
    <material name="atlas" texture="atlas" specular="0" shininess="0"/>
    {nl.join(meshes)}
  </asset>
  <worldbody>
    <light directional="true" pos="0 0 3" dir="0.3 0.2 -1" diffuse="0.25 0.25 0.25" specular="0 0 0"
           castshadow="false"/>
    {nl.join(visuals)}
    {nl.join(contacts)}
    <body name="robot">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="yaw" type="hinge" axis="0 0 1"/>
      <geom name="robot" type="cylinder" size="{ROBOT_RADIUS} {(ROBOT_TOP - ROBOT_BOTTOM) / 2:.4g}"
            pos="0 0 {(ROBOT_TOP + ROBOT_BOTTOM) / 2:.4g}" group="{HIDDEN_GROUP}" contype="0"
            conaffinity="1" mass="1"/>
      <camera name="front" pos="{CAMERA_FORWARD} 0 {CAMERA_HEIGHT}" xyaxes="0 -1 0 0 0 1"
              fovy="{CAMERA_FOVY}"/>
    </body>
  </worldbody>
</mujoco>
"""
    return xml, atlas_img


def build_model(scene: Scene, image_size: int = IMAGE_SIZE) -> mujoco.MjModel:
    """Compile the scene and fill in its texture atlas."""
    xml, atlas_img = scene_xml(scene, image_size)
    model = mujoco.MjModel.from_xml_string(xml)
    tex = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "atlas")
    adr = model.tex_adr[tex]
    model.tex_data[adr:adr + atlas_img.size] = atlas_img.ravel()
    return model


# ================================================================================================
# The world: robot, collisions, rendering
# ================================================================================================


class Pose(NamedTuple):
    """Robot pose in the scene frame: metres and radians (yaw 0 faces +x)."""

    x: float
    y: float
    yaw: float


@dataclass
class CollisionEvent:
    """One collision: from the first blocked sub-step until ``RECOVER_TIME_S`` free of contact.

    ``major`` is set by a frontal crash or by being stuck (``reason``); events that end without
    either are minor. ``end_time`` is None while the event lasts.
    """

    start_time: float  # s of sim time
    category: str  # what was hit first: wall, chamfer, box, sofa, table, chair, low_contrast, glass
    pose: Pose  # where the robot was when it first hit
    major: bool = False
    reason: str = ""  # "frontal" or "stuck" for a major event
    end_time: float | None = None
    stuck_time: float = 0.0  # s blocked without progress so far

    @property
    def kind(self) -> str:
        return "major" if self.major else "minor"


class StepResult(NamedTuple):
    """What :meth:`World.step` returns; unpacks as ``observation, pose, collision``."""

    observation: np.ndarray | None  # (H, W, 3) uint8 RGB, None when step(render=False)
    pose: Pose
    collision: CollisionEvent | None  # the ongoing event if the robot was blocked in this step


_LIVE_RENDERERS: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_renderers() -> None:  # before interpreter teardown, where GL cleanup can misbehave
    for world in list(_LIVE_RENDERERS):
        world.close()


def wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def unicycle(pose: Pose, v: float, w: float, dt: float) -> Pose:
    """Exact differential-drive motion: an arc of speed v and turn rate w for dt seconds."""
    x, y, th = pose
    if abs(w) < 1e-9:
        return Pose(x + v * dt * math.cos(th), y + v * dt * math.sin(th), th)
    th1 = th + w * dt
    r = v / w
    return Pose(x + r * (math.sin(th1) - math.sin(th)), y - r * (math.cos(th1) - math.cos(th)),
                wrap_angle(th1))


class World:
    """A scene, the robot in it, its camera, and its collision record.

    Args:
        scene: a :class:`Scene`, or a seed for :func:`generate_scene`.
        image_size: camera width = height in pixels.
        dt: sim seconds per :meth:`step`.

    The interface used by data generation and closed-loop evaluation:

    - :meth:`reset` ``(seed=None, pose=None) -> image``: robot at ``pose`` or at a random free
      pose drawn from ``seed``; clears time and collisions.
    - :meth:`step` ``(v, w) -> (observation, pose, collision)``.
    - :meth:`render` ``() -> (H, W, 3) uint8``; :meth:`render_depth` ``() -> (H, W) float32 m``.
    - :meth:`top_down_map` ``() -> (H, W, 3) uint8`` with :attr:`map_extent` for plots.
    - :attr:`events`, :meth:`collision_counts`, :attr:`pose`, :attr:`time`.
    """

    def __init__(self, scene: Scene | int, image_size: int = IMAGE_SIZE, dt: float = CONTROL_DT):
        self.scene = scene if isinstance(scene, Scene) else generate_scene(int(scene))
        self.image_size = int(image_size)
        self.dt = float(dt)
        self.model = build_model(self.scene, self.image_size)
        self.data = mujoco.MjData(self.model)
        robot_geom = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, "robot")
        self._robot_geom = robot_geom
        self._geom_category = [
            self.model.geom(g).name.rsplit("_", 1)[0] for g in range(self.model.ngeom)
        ]
        self._renderer: mujoco.Renderer | None = None
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "front")
        self._option = mujoco.MjvOption()
        self._option.geomgroup[HIDDEN_GROUP] = 0  # contact geoms and the robot's own body
        self._rgb = np.empty((self.image_size, self.image_size, 3), np.uint8)
        self._grids: dict[float, OccupancyGrid] = {}
        self.pose = Pose(0.0, 0.0, 0.0)
        self.time = 0.0
        self.events: list[CollisionEvent] = []
        self._event: CollisionEvent | None = None
        self._free_time = 0.0
        self._depth = 0.0
        self.reset(seed=0, render=False)

    # ---- state --------------------------------------------------------------------------------

    def occupancy(self, resolution: float = GRID_RESOLUTION) -> OccupancyGrid:
        """The scene's occupancy grid at the robot's height (cached per resolution)."""
        if resolution not in self._grids:
            self._grids[resolution] = OccupancyGrid.from_parts(self.scene.parts, self.scene.size,
                                                               resolution)
        return self._grids[resolution]

    def reset(self, seed: int | None = None, pose: Pose | tuple | None = None,
              render: bool = True) -> np.ndarray | None:
        """Put the robot at ``pose``, or at a random free pose (0.4 m clear, reachable, random
        heading) drawn from ``seed``; zero the clock and the collision record.

        A pose inside an obstacle is allowed (a planted overlap): it shows up as a collision on
        the next step, and the robot can only move out of it.

        Returns:
            The camera image (H, W, 3) uint8, or None with ``render=False``.
        """
        if pose is None:
            rng = np.random.default_rng(seed)
            x, y = self.occupancy().sample_point(rng, 0.4)
            pose = Pose(x, y, float(rng.uniform(-math.pi, math.pi)))
        self.pose = Pose(float(pose[0]), float(pose[1]), wrap_angle(float(pose[2])))
        self.time = 0.0
        self.events = []
        self._event = None
        self._free_time = 0.0
        self._depth, _, _ = self._probe(self.pose)
        self._set_qpos(self.pose)
        return self.render() if render else None

    def collision_counts(self) -> dict[str, int]:
        """{"minor": n, "major": m} over :attr:`events` (an ongoing event counts as it stands)."""
        major = sum(e.major for e in self.events)
        return {"minor": len(self.events) - major, "major": major}

    def in_collision(self) -> bool:
        """True if the robot overlaps an obstacle now (only possible after a planted pose)."""
        return self._probe(self.pose)[0] > 0.0

    # ---- motion and collisions ----------------------------------------------------------------

    def _set_qpos(self, pose: Pose) -> None:
        self.data.qpos[0], self.data.qpos[1], self.data.qpos[2] = pose
        mujoco.mj_kinematics(self.model, self.data)

    def _probe(self, pose: Pose) -> tuple[float, np.ndarray | None, int]:
        """Contacts of the robot at ``pose``: (penetration depth m (0: none), unit normal in the
        plane pointing from the obstacle to the robot, geom id hit), for the deepest contact.

        The robot is an upright cylinder, so the normal of a contact on its side is radial: it
        is taken from the contact point rather than from MuJoCo's contact frame, whose sign is
        unreliable at near-zero penetration.
        """
        self._set_qpos(pose)
        mujoco.mj_collision(self.model, self.data)
        n = self.data.ncon
        if n == 0:
            return 0.0, None, -1
        contacts = self.data.contact
        dist = contacts.dist[:n]
        k = int(np.argmin(dist))
        if dist[k] >= 0.0:
            return 0.0, None, -1
        g1, g2 = contacts.geom[k]
        other = int(g2 if g1 == self._robot_geom else g1)
        normal = np.array([pose.x, pose.y]) - np.array(contacts.pos[k][:2])
        length = float(np.linalg.norm(normal))
        if length < 1e-6:  # contact at the centre (a deep planted overlap): use MuJoCo's frame
            normal = np.array(contacts.frame[k][:2], dtype=float)  # from geom1 to geom2
            normal = -normal if g1 == self._robot_geom else normal
            length = float(np.linalg.norm(normal)) or 1.0
        return float(-dist[k]), normal / length, other

    def step(self, v: float, w: float, render: bool = True, dt: float | None = None) -> StepResult:
        """Drive with forward speed ``v`` (m/s) and turn rate ``w`` (rad/s) for ``dt`` (default
        :attr:`dt`) seconds of sim time.

        The motion is split into sub-steps of at most 2 cm and 0.1 rad. A sub-step that would
        overlap an obstacle is rejected: the robot slides along the obstacle if that is free,
        else keeps its position (turning in place is always possible for a round robot). A slide
        that overlaps by at most ``SLIDE_PUSH_OUT`` (a straight slide past a convex corner, or
        along a face the robot already touches) is pushed back out along its contact normal,
        so a grazing robot rounds a corner instead of being pinned at it. Any
        rejected sub-step makes this a blocked step, which opens or continues a collision event
        (see the module docstring for minor / major).

        Returns:
            (observation, pose, collision): the camera image (None if not ``render``), the new
            pose, and the ongoing :class:`CollisionEvent` if the robot was blocked, else None.
        """
        dt = self.dt if dt is None else float(dt)
        v = float(np.clip(v, -MAX_V, MAX_V))
        w = float(np.clip(w, -MAX_W, MAX_W))
        n = max(1, math.ceil(max(abs(v) * dt / SUBSTEP_TRANSLATION, abs(w) * dt / SUBSTEP_ROTATION)))
        h = dt / n
        start = self.pose
        blocked, hit = False, None  # hit: (normal, geom) of the first blocked sub-step
        pose = self.pose
        for _ in range(n):
            target = unicycle(pose, v, w, h)
            depth, normal, geom = self._probe(target)
            if depth == 0.0 or depth < self._depth - 1e-9:  # free, or backing out of an overlap
                pose, self._depth = target, depth
                continue
            blocked = True
            if hit is None:
                hit = (normal, geom)
            moved = np.array(target[:2]) - np.array(pose[:2])
            along = moved - min(float(moved @ normal), 0.0) * normal  # drop the motion into the obstacle
            candidate = Pose(float(pose.x + along[0]), float(pose.y + along[1]), target.yaw)
            d2, normal2, _ = self._probe(candidate)
            if 0.0 < d2 <= SLIDE_PUSH_OUT:  # a grazing slide (round a corner, along a face it
                out = (d2 + 1e-6) * normal2  # touches) overlaps a hair: step back out of it
                candidate = Pose(candidate.x + float(out[0]), candidate.y + float(out[1]), target.yaw)
                d2, _, _ = self._probe(candidate)
            slid = d2 == 0.0 or d2 < self._depth - 1e-9
            if slid:
                pose, self._depth = candidate, d2
            else:
                pose = Pose(pose.x, pose.y, target.yaw)
        self.pose = pose
        self._set_qpos(pose)
        self.time += dt
        event = self._update_collisions(blocked, hit, start, v, dt)
        return StepResult(self.render() if render else None, self.pose, event)

    def _update_collisions(self, blocked: bool, hit, start: Pose, v: float,
                           dt: float) -> CollisionEvent | None:
        if not blocked:
            if self._event is not None:
                self._free_time += dt
                if self._free_time >= RECOVER_TIME_S:
                    self._event.end_time = self.time
                    self._event = None
            return None
        normal, geom = hit
        if self._event is None:
            self._event = CollisionEvent(self.time - dt, self._geom_category[geom], start)
            self.events.append(self._event)
        event = self._event
        self._free_time = 0.0
        bearing = wrap_angle(math.atan2(-normal[1], -normal[0]) - start.yaw)
        if abs(bearing) <= FRONTAL_HALF_ANGLE and v >= FRONTAL_SPEED and not event.major:
            event.major, event.reason = True, "frontal"
        progress = math.hypot(self.pose.x - start.x, self.pose.y - start.y)
        if progress <= 0.5 * abs(v) * dt:
            event.stuck_time += dt
            if event.stuck_time > STUCK_TIME_S and not event.major:
                event.major, event.reason = True, "stuck"
        return event

    # ---- rendering ----------------------------------------------------------------------------

    def _get_renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size,
                                             max_geom=16)  # the two visual meshes
            _LIVE_RENDERERS.add(self)
        return self._renderer

    def render(self) -> np.ndarray:
        """The forward camera's image at the current pose: (H, W, 3) uint8 RGB (a new array)."""
        renderer = self._get_renderer()
        mujoco.mj_camlight(self.model, self.data)  # camera pose from the body pose
        renderer.update_scene(self.data, self._camera, self._option)
        renderer.render(out=self._rgb)
        return self._rgb.copy()

    def render_depth(self) -> np.ndarray:
        """Depth along the camera axis at the current pose: (H, W) float32 metres."""
        renderer = self._get_renderer()
        mujoco.mj_camlight(self.model, self.data)
        renderer.update_scene(self.data, self._camera, self._option)
        renderer.enable_depth_rendering()
        try:
            return renderer.render().copy()
        finally:
            renderer.disable_depth_rendering()

    def close(self) -> None:
        """Free the renderer (a later render makes a new one)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        _LIVE_RENDERERS.discard(self)

    # ---- the top-down map ---------------------------------------------------------------------

    @property
    def map_extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of :meth:`top_down_map`, for ``plt.imshow(extent=...)``."""
        return 0.0, self.scene.size[0], 0.0, self.scene.size[1]

    def top_down_map(self, pixels_per_metre: float = 20.0) -> np.ndarray:
        """A plan of the scene for plots: (H, W, 3) uint8 RGB, row 0 at the top (y_max).

        Floors in their room colours, walls dark grey, obstacles by kind (tables and chairs
        show their tops as outlines and their legs as dots; glass is drawn cyan).
        """
        s = pixels_per_metre
        w, h = (int(math.ceil(v * s)) for v in self.scene.size)
        img = np.full((h, w, 3), 40, np.uint8)

        def poly(part: Part) -> np.ndarray:
            if part.shape == "box":
                return np.round(footprint(part) * s).astype(np.int32)
            return np.array([[0, 0]], np.int32)

        floor_colour = {r.floor.name: r.floor.rgb1 for r in self.scene.regions}
        for part in self.scene.parts:
            if part.category == "floor":
                rgb = np.array(floor_colour[part.material]) * 0.6 + 0.4
                cv2.fillPoly(img, [poly(part)], tuple(int(255 * c) for c in rgb))
        for part in self.scene.parts:
            cat = part.category
            if cat in ("floor", "ceiling", "poster"):
                continue
            if cat in ("wall", "chamfer"):
                cv2.fillPoly(img, [poly(part)], (90, 90, 90))
                continue
            colour = (0, 200, 230) if cat == "glass" else tuple(int(255 * c) for c in part.rgba[:3])
            if part.shape == "cylinder":
                centre = tuple(int(round(v * s)) for v in part.pos[:2])
                cv2.circle(img, centre, max(1, int(round(part.size[0] * s))), colour, -1)
            elif part.blocks_robot():
                cv2.fillPoly(img, [poly(part)], colour)
                if cat == "glass":
                    cv2.polylines(img, [poly(part)], True, colour, 2)
            elif part.category in ("table", "chair") and part.size[2] < 0.05:  # tops, above it
                cv2.polylines(img, [poly(part)], True, colour, 1)
        # chamfers reach past the corridor corners into the void: keep the void dark
        inside = np.zeros((h, w), np.uint8)
        for part in self.scene.parts:
            if part.category in ("floor", "wall"):
                cv2.fillPoly(inside, [poly(part)], 1)
        img[inside == 0] = 40
        return img[::-1].copy()


# ================================================================================================
# Rendering speed
# ================================================================================================


def render_fps(seconds: float = 2.0, seed: int = 0, image_size: int = IMAGE_SIZE) -> float:
    """Camera frames per second: a scene from ``seed``, the robot driving along, rendering as
    fast as it can for ``seconds`` (scene update, render and read-back; no collisions)."""
    world = World(generate_scene(seed, rows=2, cols=2), image_size=image_size)
    grid = world.occupancy()
    rng = np.random.default_rng(seed)
    poses = [Pose(*grid.sample_point(rng, 0.4), float(rng.uniform(-math.pi, math.pi)))
             for _ in range(64)]
    try:
        for pose in poses[:8]:  # warm up
            world._set_qpos(pose)
            world.render()
        frames, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            world._set_qpos(poses[frames % len(poses)])
            world.render()
            frames += 1
        return frames / (time.perf_counter() - start)
    finally:
        world.close()
