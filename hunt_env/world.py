"""The one module that talks to PyBullet: client, bodies, stepping, contacts, rendering.

Static bodies use maximal coordinates (plain Bullet rigid bodies): as fixed-base
multibodies each would cost time every physics step even when far away.

Bodies are pooled: every distinct obstacle shape (kind and quantised size, see
``hunt_env.scenes``) gets one collision and one visual shape, and bodies of that shape
are created once and reused across resets by moving them; unused ones are parked far
below the ground.  Resetting therefore never reconnects PyBullet and memory stays flat.

Every static body is put to sleep when it is created (:meth:`World._static_body`): PyBullet
leaves them awake, and an awake body costs its bounding-box update and a transform
notification every physics step, most of ``stepSimulation`` with a few hundred trees.  A
sleeping static body still collides with the vehicle and stops rays as before (moving it
updates its bounding box), so the simulation is unchanged.

Physics: the vehicle is a single rigid body (mass and inertia from
:class:`~hunt_env.vehicle.VehicleParams`, PyBullet's default damping removed).  Each
physics step applies the four motor thrusts at the motor positions along +z_B, the rotor
drag torque about z_B and the linear body drag at the centre of mass.  Motor lag is
integrated here too, per physics step.  The simulated vehicle is the published one
unless :meth:`World.set_plant` gives it other true values (``realism="field"``: mass,
thrust per commanded newton, asymmetric motor lag, yaw-torque ratio, drag); with wind
(:mod:`hunt_env.wind`) the drag acts on the airspeed.
"""

from __future__ import annotations

import math
import pkgutil
import warnings
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from hunt_env.camera import CameraParams
from hunt_env.frames import quat_from_xyzw, quat_to_xyzw
from hunt_env.realism import PlantParams
from hunt_env.scenes.base import Obstacle, Scene
from hunt_env.vehicle import VehicleParams, motor_positions

__all__ = ["World", "VehicleState"]

_PARK = (0.0, 0.0, -500.0)  # where unused pooled bodies wait (below the ground plane)
_COLORS = {
    "cylinder": (0.45, 0.30, 0.18, 1.0),
    "box": (0.62, 0.62, 0.66, 1.0),
    "sphere": (0.18, 0.45, 0.20, 1.0),
    "target": (0.95, 0.35, 0.05, 1.0),
    "vehicle": (0.1, 0.1, 0.9, 1.0),
    "ground": (0.55, 0.50, 0.38, 1.0),
}


@dataclass
class VehicleState:
    """Ground truth of the vehicle in W (SI units)."""

    p_WB: np.ndarray
    q_WB: np.ndarray
    v_WB: np.ndarray
    omega_B: np.ndarray
    R_WB: np.ndarray


def _prism_mesh(radius: float, height: float, sides: int = 8):
    """Low-poly vertical prism (sides only): a cheap visual shape for a trunk."""
    a = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    verts = [[x, y, -height / 2] for x, y in ring] + [[x, y, height / 2] for x, y in ring]
    idx = []
    for i in range(sides):
        j = (i + 1) % sides
        idx += [i, j, sides + j, i, sides + j, sides + i]
    # top cap, so that a camera looking down sees the trunk
    for i in range(1, sides - 1):
        idx += [sides, sides + i, sides + i + 1]
    return verts, idx


_GOLDEN = (1.0 + math.sqrt(5.0)) / 2.0
# fmt: off
#: The icosahedron's 12 vertices (unscaled) and 20 triangles (vertex indices).
_ICOSAHEDRON_VERTICES = (
    (-1, _GOLDEN, 0), (1, _GOLDEN, 0), (-1, -_GOLDEN, 0), (1, -_GOLDEN, 0),
    (0, -1, _GOLDEN), (0, 1, _GOLDEN), (0, -1, -_GOLDEN), (0, 1, -_GOLDEN),
    (_GOLDEN, 0, -1), (_GOLDEN, 0, 1), (-_GOLDEN, 0, -1), (-_GOLDEN, 0, 1),
)
_ICOSAHEDRON_FACES = (
    (0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11),
    (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8),
    (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9),
    (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1),
)
# fmt: on


def _icosphere_mesh(radius: float):
    """Icosahedron (20 faces): a cheap visual shape for a crown or a bush."""
    v = np.array(_ICOSAHEDRON_VERTICES, dtype=float)
    v *= radius / np.linalg.norm(v[0])
    return v.tolist(), [i for face in _ICOSAHEDRON_FACES for i in face]


_GROUND_TILE = 20.0  # m
_GROUND_TILES = 6  # per side: the grid spans 120 m, beyond any camera's far plane


def _ground_grid_mesh(tile: float, n: int):
    """A flat n x n grid of square tiles centred on the origin (two triangles each)."""
    xs = (np.arange(n + 1) - n / 2) * tile
    verts = [[float(x), float(y), 0.0] for x in xs for y in xs]
    idx = []
    for i in range(n):
        for j in range(n):
            a = i * (n + 1) + j
            b, c2, d = a + 1, a + n + 1, a + n + 2
            idx += [a, c2, d, a, d, b]
    return verts, idx


def _aabb_half_extents(ob: Obstacle) -> tuple[float, float, float]:
    """Half extents of the obstacle's axis-aligned bounding box in W [m]."""
    if ob.kind == "cylinder":
        return (ob.size[0], ob.size[0], 0.5 * ob.size[1])
    if ob.kind == "box":
        c, s = abs(math.cos(ob.yaw)), abs(math.sin(ob.yaw))
        hx, hy, hz = ob.size
        return (c * hx + s * hy, s * hx + c * hy, hz)
    return (ob.size[0],) * 3


_EGL_OK: bool | None = None

_EGL_PROBE = """
import pkgutil, pybullet as pb
c = pb.connect(pb.DIRECT)
egl = pkgutil.get_loader("eglRenderer")
assert egl is not None and pb.loadPlugin(egl.get_filename(), "_eglRendererPlugin") >= 0
v = pb.createVisualShape(pb.GEOM_MESH, vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], indices=[0, 1, 2])
pb.createMultiBody(0, -1, v, [2, 0, 0])
pb.getCameraImage(16, 12, renderer=pb.ER_BULLET_HARDWARE_OPENGL)
print("EGL_OK")
"""


def _egl_probe() -> bool:
    """Whether EGL rendering works on this machine, tried once in a child process.

    On some GL stacks (Mesa llvmpipe here) loading the EGL plugin and rendering
    segfaults; a crash in a child costs a warning instead of the caller's process.
    """
    global _EGL_OK
    if _EGL_OK is None:
        import subprocess
        import sys

        try:
            out = subprocess.run([sys.executable, "-c", _EGL_PROBE], capture_output=True, text=True, timeout=60)
            _EGL_OK = out.returncode == 0 and "EGL_OK" in out.stdout
        except (OSError, subprocess.SubprocessError):
            _EGL_OK = False
    return _EGL_OK


class World:
    """A PyBullet client holding one vehicle, a ground plane, pooled obstacles and a target.

    :param vehicle: published vehicle parameters: the geometry, and the simulated vehicle
        until :meth:`set_plant` says otherwise.
    :param physics_freq: physics rate [Hz].
    :param gui: open the PyBullet GUI instead of DIRECT.
    :param renderer: ``"tiny"`` (CPU TinyRenderer) or ``"egl"`` (EGL plugin when available,
        falls back to tiny with a warning).
    """

    def __init__(self, vehicle: VehicleParams, physics_freq: float, gui: bool = False, renderer: str = "tiny"):
        self.vehicle = vehicle
        self.dt = 1.0 / physics_freq
        self.client = pb.connect(pb.GUI if gui else pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("could not connect to PyBullet")
        c = self.client
        pb.setGravity(0, 0, -vehicle.gravity, physicsClientId=c)
        pb.setTimeStep(self.dt, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSolverIterations=5, deterministicOverlappingPairs=1, physicsClientId=c)
        self._renderer = pb.ER_TINY_RENDERER
        self._egl_plugin = None
        if renderer == "egl" and not gui:
            plugin = -1
            if _egl_probe():
                egl = pkgutil.get_loader("eglRenderer")
                plugin = pb.loadPlugin(egl.get_filename(), "_eglRendererPlugin", physicsClientId=c)
            if plugin >= 0:
                self._egl_plugin = plugin
                self._renderer = pb.ER_BULLET_HARDWARE_OPENGL
            else:
                warnings.warn("EGL rendering does not work here; using the TinyRenderer", RuntimeWarning, stacklevel=2)
        elif renderer not in ("tiny", "egl"):
            raise ValueError(f"renderer must be 'tiny' or 'egl', got {renderer!r}")

        ground_col = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        self.ground = self._static_body(ground_col, -1, [0, 0, 0])
        # PyBullet gives a visual-less plane a default infinite visual: hide it.
        pb.changeVisualShape(self.ground, -1, rgbaColor=[1, 1, 1, 0], physicsClientId=c)
        # The ground's visual is a grid of small tiles that follows the camera: the
        # TinyRenderer does not clip triangles, and one huge ground triangle reaching
        # behind the camera costs more than many small ones.
        v, idx = _ground_grid_mesh(_GROUND_TILE, _GROUND_TILES)
        ground_vis = pb.createVisualShape(
            pb.GEOM_MESH, vertices=v, indices=idx, rgbaColor=_COLORS["ground"], physicsClientId=c
        )
        self._ground_visual = self._static_body(-1, ground_vis, [0, 0, 0])

        r, h = vehicle.collision_radius, vehicle.frame_height
        vcol = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=r, height=h, physicsClientId=c)
        # The visual is smaller than the collision cylinder so the onboard camera (mounted
        # ahead of the core) never sees its own airframe.
        vvis = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=[0.05, 0.05, 0.02], rgbaColor=_COLORS["vehicle"], physicsClientId=c
        )
        self.body = pb.createMultiBody(vehicle.mass, vcol, vvis, [0, 0, 1], physicsClientId=c)
        pb.changeDynamics(
            self.body,
            -1,
            localInertiaDiagonal=list(vehicle.inertia),
            linearDamping=0.0,
            angularDamping=0.0,
            physicsClientId=c,
        )
        self._r_motor = motor_positions(vehicle)
        self._r_motor_t = [tuple(map(float, r)) for r in self._r_motor]
        self._use_plant(PlantParams.nominal(vehicle))
        self._f = [vehicle.hover_thrust] * 4

        self._shapes: dict[tuple, tuple[int, int]] = {}
        self._pool: dict[tuple, list[int]] = {}
        self._active: list[int] = []
        self._shown = np.zeros(0, dtype=bool)
        self._body_shown: dict[int, bool] = {}  # transparency state of every pooled body
        self.obstacle_ids: set[int] = set()
        self._target_bodies: dict[str, int] = {}
        self.target_body: int | None = None
        self.scene: Scene | None = None

    def _use_plant(self, plant: PlantParams) -> None:
        self.plant = plant
        self._kappa = float(plant.rotor_drag_coefficient)
        self._drag_t = tuple(map(float, plant.body_drag))
        self._thrust_scale = float(plant.thrust_scale)
        self._lag_up = 1.0 - math.exp(-self.dt / plant.motor_time_constant_up)
        self._lag_down = 1.0 - math.exp(-self.dt / plant.motor_time_constant_down)

    def set_plant(self, plant: PlantParams) -> None:
        """Simulate ``plant``'s true values from now on (the body's mass and inertia too);
        call :meth:`reset_vehicle` after it."""
        true = plant.vehicle(self.vehicle)
        pb.changeDynamics(
            self.body, -1, mass=true.mass, localInertiaDiagonal=list(true.inertia), physicsClientId=self.client
        )
        self._use_plant(plant)

    # ----------------------------------------------------------------- scene building
    def _static_body(self, col: int, vis: int, p_W) -> int:
        """A static (zero-mass, maximal-coordinate) body at ``p_W``, asleep (see the module
        documentation)."""
        c = self.client
        body = pb.createMultiBody(0, col, vis, p_W, useMaximalCoordinates=True, physicsClientId=c)
        pb.changeDynamics(body, -1, activationState=pb.ACTIVATION_STATE_SLEEP, physicsClientId=c)
        return body

    def _shape(self, key: tuple) -> tuple[int, int]:
        if key in self._shapes:
            return self._shapes[key]
        c = self.client
        kind, size = key[0], key[1]
        if kind == "cylinder":
            radius, height = size
            col = pb.createCollisionShape(pb.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=c)
            v, idx = _prism_mesh(radius, height)
            vis = pb.createVisualShape(
                pb.GEOM_MESH, vertices=v, indices=idx, rgbaColor=_COLORS["cylinder"], physicsClientId=c
            )
        elif kind == "box" or kind == "target":
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(size), physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(size), rgbaColor=_COLORS[kind], physicsClientId=c)
        elif kind == "sphere":
            col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=size[0], physicsClientId=c)
            v, idx = _icosphere_mesh(size[0])
            vis = pb.createVisualShape(
                pb.GEOM_MESH, vertices=v, indices=idx, rgbaColor=_COLORS["sphere"], physicsClientId=c
            )
        else:
            raise ValueError(f"unknown obstacle kind {kind!r}")
        self._shapes[key] = (col, vis)
        return col, vis

    def _take(self, key: tuple, used: dict[tuple, int]) -> int:
        pool = self._pool.setdefault(key, [])
        i = used.get(key, 0)
        used[key] = i + 1
        if i < len(pool):
            return pool[i]
        col, vis = self._shape(key)
        body = self._static_body(col, vis, _PARK)
        pool.append(body)
        return body

    def build(self, scene: Scene) -> None:
        """Place ``scene``'s obstacles and target, reusing pooled bodies."""
        c = self.client
        used: dict[tuple, int] = {}
        active = []
        for ob in scene.obstacles:
            body = self._take((ob.kind, tuple(ob.size)), used)
            q = quat_to_xyzw(np.array([math.cos(ob.yaw / 2), 0, 0, math.sin(ob.yaw / 2)]))
            pb.resetBasePositionAndOrientation(body, ob.position, q, physicsClientId=c)
            active.append(body)
        newly_free = set(self._active) - set(active)
        for body in newly_free:
            pb.resetBasePositionAndOrientation(body, _PARK, [0, 0, 0, 1], physicsClientId=c)
            self._set_shown(body, False, None)
        self._active = active
        self.obstacle_ids = set(active)
        self._cull_centre = np.array([o.position for o in scene.obstacles], dtype=float).reshape(-1, 3)
        self._cull_half = np.array([_aabb_half_extents(o) for o in scene.obstacles], dtype=float).reshape(-1, 3)
        self._cull_colour = [_COLORS[o.kind] for o in scene.obstacles]
        self._shown = np.array([self._body_shown.get(b, True) for b in active], dtype=bool)
        # target
        for body in self._target_bodies.values():
            pb.resetBasePositionAndOrientation(body, _PARK, [0, 0, 0, 1], physicsClientId=c)
        self.target_body = None
        if scene.target is not None:
            kind = scene.target.kind
            if kind not in self._target_bodies:
                col, vis = self._shape(("target", tuple(scene.target.half_extents)))
                self._target_bodies[kind] = self._static_body(col, vis, _PARK)
            self.target_body = self._target_bodies[kind]
            self.move_target(scene.target.path.position(0.0), scene.target.path.yaw(0.0))
        self.scene = scene

    def move_target(self, p_W: np.ndarray, yaw: float) -> None:
        if self.target_body is None:
            return
        q = [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]
        pb.resetBasePositionAndOrientation(self.target_body, list(p_W), q, physicsClientId=self.client)

    @property
    def n_pooled_bodies(self) -> int:
        return sum(len(v) for v in self._pool.values()) + len(self._target_bodies)

    # ----------------------------------------------------------------- vehicle
    def reset_vehicle(self, p_W, q_WB, v_W=(0, 0, 0), omega_W=(0, 0, 0), motor_thrust=None) -> None:
        """Place the vehicle; the motors at ``motor_thrust`` [N] (default: the simulated
        vehicle's hover thrust)."""
        c = self.client
        pb.resetBasePositionAndOrientation(self.body, list(p_W), quat_to_xyzw(q_WB), physicsClientId=c)
        pb.resetBaseVelocity(self.body, list(v_W), list(omega_W), physicsClientId=c)
        thrust = np.full(4, self.hover_thrust) if motor_thrust is None else motor_thrust
        self._f = [float(t) for t in thrust]

    @property
    def hover_thrust(self) -> float:
        """Per-motor thrust that holds the simulated vehicle up [N]."""
        return self.plant.hover_thrust(self.vehicle.gravity)

    @property
    def motor_thrust(self) -> np.ndarray:
        """Current (lagged) motor thrusts [N]."""
        return np.array(self._f)

    def state(self) -> VehicleState:
        c = self.client
        p, q = pb.getBasePositionAndOrientation(self.body, physicsClientId=c)
        v, w = pb.getBaseVelocity(self.body, physicsClientId=c)
        R_WB = np.array(pb.getMatrixFromQuaternion(q, physicsClientId=c)).reshape(3, 3)
        return VehicleState(np.array(p), quat_from_xyzw(q), np.array(v), R_WB.T @ np.array(w), R_WB)

    def step(self, f_cmd: np.ndarray | None = None, rate_loop=None, wind_W=None) -> bool:
        """One physics step with motor commands ``f_cmd`` [N] (or ``rate_loop(state)``).

        ``rate_loop`` is the onboard controller of the ``ctbr`` action: it is called with
        the current state every physics step and returns motor commands.  A motor's
        thrust follows ``thrust_scale * f_cmd`` with the plant's lag (up or down).
        ``wind_W`` [m/s] (three floats, ``None``: calm air) is the air's velocity in W
        during the step: the body drag acts on the airspeed ``v - wind_W``.
        Returns whether the vehicle touched anything during the step.
        """
        # Scalar Python on 3-vectors: this runs at the physics rate and numpy's per-call
        # overhead would dominate.
        c, body = self.client, self.body
        p, q = pb.getBasePositionAndOrientation(body, physicsClientId=c)
        v, w = pb.getBaseVelocity(body, physicsClientId=c)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = pb.getMatrixFromQuaternion(q, physicsClientId=c)
        if rate_loop is not None:
            omega_B = np.array(
                [
                    r00 * w[0] + r10 * w[1] + r20 * w[2],
                    r01 * w[0] + r11 * w[1] + r21 * w[2],
                    r02 * w[0] + r12 * w[1] + r22 * w[2],
                ]
            )
            f_cmd = rate_loop(omega_B)
        if isinstance(f_cmd, np.ndarray):  # Python floats: the same values, cheaper arithmetic
            f_cmd = f_cmd.tolist()
        up, down, k = self._lag_up, self._lag_down, self._thrust_scale
        f = [fi + (up if k * ci > fi else down) * (k * ci - fi) for fi, ci in zip(self._f, f_cmd)]
        self._f = f
        for i in range(4):
            pb.applyExternalForce(body, -1, (0.0, 0.0, f[i]), self._r_motor_t[i], pb.LINK_FRAME, physicsClientId=c)
        k = self._kappa
        tau_z = k * (f[0] - f[1] + f[2] - f[3])
        # World-frame torque and drag: PyBullet's LINK_FRAME torque on a base is unreliable.
        dx, dy, dz = self._drag_t
        if wind_W is not None:
            v = (v[0] - wind_W[0], v[1] - wind_W[1], v[2] - wind_W[2])
        bx = -dx * (r00 * v[0] + r10 * v[1] + r20 * v[2])
        by = -dy * (r01 * v[0] + r11 * v[1] + r21 * v[2])
        bz = -dz * (r02 * v[0] + r12 * v[1] + r22 * v[2])
        drag_W = (r00 * bx + r01 * by + r02 * bz, r10 * bx + r11 * by + r12 * bz, r20 * bx + r21 * by + r22 * bz)
        pb.applyExternalTorque(body, -1, (r02 * tau_z, r12 * tau_z, r22 * tau_z), pb.WORLD_FRAME, physicsClientId=c)
        pb.applyExternalForce(body, -1, drag_W, p, pb.WORLD_FRAME, physicsClientId=c)
        pb.stepSimulation(physicsClientId=c)
        return len(pb.getContactPoints(bodyA=body, physicsClientId=c)) > 0

    def contact_bodies(self) -> set[int]:
        return {cp[2] for cp in pb.getContactPoints(bodyA=self.body, physicsClientId=self.client)}

    # ----------------------------------------------------------------- sensing
    @staticmethod
    def _view_projection(cam: CameraParams, p_WC: np.ndarray, R_WC: np.ndarray):
        # OpenGL camera: x right, y up, looking along -z (C is OpenCV: y down, z forward).
        R_WG = R_WC @ np.diag([1.0, -1.0, -1.0])
        T = np.eye(4)
        T[:3, :3] = R_WG.T
        T[:3, 3] = -R_WG.T @ p_WC
        view = T.T.reshape(-1).tolist()  # column-major
        n, f = cam.near, cam.far
        W, H = cam.width, cam.height
        P = np.zeros((4, 4))
        P[0, 0] = 2 * cam.fx / W
        P[1, 1] = 2 * cam.fy / H
        # The TinyRenderer samples at integer pixel corners; shift by half a pixel so that
        # pixel (u, v) is the ray through its centre (u + 0.5, v + 0.5), as CameraParams says.
        P[0, 2] = 1.0 / W
        P[1, 2] = 1.0 / H
        P[2, 2] = -(f + n) / (f - n)
        P[2, 3] = -2 * f * n / (f - n)
        P[3, 2] = -1.0
        return view, P.T.reshape(-1).tolist()

    def _cull(self, cam: CameraParams, p_WC: np.ndarray, R_WC: np.ndarray) -> None:
        """Hide obstacles that cannot appear in this camera's view.

        The TinyRenderer transforms every visible triangle in the world; it skips fully
        transparent shapes, so obstacles whose bounding box misses the view frustum are
        made transparent (toggling only those that change).  The ground's visual grid is
        moved under the camera first.
        """
        snap = _GROUND_TILE * np.round(np.asarray(p_WC[:2]) / _GROUND_TILE)
        pb.resetBasePositionAndOrientation(
            self._ground_visual, [float(snap[0]), float(snap[1]), 0.0], [0, 0, 0, 1], physicsClientId=self.client
        )
        if not len(self._active):
            return
        # Frustum test of each obstacle's axis-aligned box: hidden when all eight corners
        # lie outside one of the side planes (5 % wide of the view), behind the camera or
        # beyond ``far``.  For a plane n . p_C > b that is min over the corners of n . p_C
        # > b, and over a box of centre c and half extents h the minimum is
        # n . c_C - |R_WC n| . h: no corners needed.
        th = 0.5 * cam.width / cam.fx * 1.05
        tv = 0.5 * cam.height / cam.fy * 1.05
        n_C = np.array(
            [[1.0, 0.0, -th], [-1.0, 0.0, -th], [0.0, 1.0, -tv], [0.0, -1.0, -tv], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]
        ).T  # (3, 6): x > th z, -x > th z, y > tv z, -y > tv z, z < 0, z > far
        b = np.array([0.0, 0.0, 0.0, 0.0, 0.0, cam.far])
        nearest = ((self._cull_centre - p_WC) @ R_WC) @ n_C - self._cull_half @ np.abs(R_WC @ n_C)  # (M, 6)
        show = ~np.any(nearest > b, axis=1)
        for i in np.flatnonzero(show != self._shown):
            self._set_shown(self._active[i], bool(show[i]), self._cull_colour[i])
        self._shown = show

    def _set_shown(self, body: int, shown: bool, colour) -> None:
        if self._body_shown.get(body, True) == shown:
            return
        rgba = colour if shown else (1.0, 1.0, 1.0, 0.0)
        pb.changeVisualShape(body, -1, rgbaColor=rgba, physicsClientId=self.client)
        self._body_shown[body] = shown

    def _camera_image(self, cam: CameraParams, p_WC: np.ndarray, R_WC: np.ndarray, **kw):
        """Cull, then one ``getCameraImage`` of the camera at ``p_WC``, ``R_WC``."""
        self._cull(cam, p_WC, R_WC)
        view, proj = self._view_projection(cam, p_WC, R_WC)
        return pb.getCameraImage(
            cam.width,
            cam.height,
            view,
            proj,
            renderer=self._renderer,
            flags=pb.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
            **kw,
        )

    def render_depth(self, cam: CameraParams, p_WC: np.ndarray, R_WC: np.ndarray) -> np.ndarray:
        """Metric z-depth image (H, W) [m] of the camera at ``p_WC``, ``R_WC``; 0 = no return."""
        zbuf = self._camera_image(cam, p_WC, R_WC)[3]
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(cam.height, cam.width)
        n, f = cam.near, cam.far
        # OpenGL depth buffer in [0, 1] -> eye-space z-depth.
        depth = f * n / (f - (f - n) * zbuf)
        depth[zbuf >= 1.0 - 1e-7] = 0.0
        return depth

    def render_rgb(self, cam: CameraParams, p_WC: np.ndarray, R_WC: np.ndarray) -> np.ndarray:
        """RGB image (H, W, 3) uint8 from a camera pose in W."""
        rgba = self._camera_image(cam, p_WC, R_WC, lightDirection=[0.4, -0.6, 1.0], shadow=0)[2]
        return np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[:, :, :3].copy()

    def first_hits(self, p_from: np.ndarray, p_to: np.ndarray) -> np.ndarray:
        """Body id of the first hit along each ray (M, 3) -> (M,), -1 where nothing is hit."""
        res = pb.rayTestBatch(p_from.tolist(), p_to.tolist(), physicsClientId=self.client)
        return np.array([r[0] for r in res], dtype=int)

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None
