"""Seeded below-canopy forests: HuntForest-v0 (mannequin search) and HuntTraverse-v0.

The vehicle starts hovering at ``start = (0, 0, altitude)`` heading +x (``start_yaw = 0``)
and flies into a forest of vertical trunks laid out ahead of it.

Placement.  Trunk centres are a saturated Poisson-disk sample: Bridson's algorithm as
:class:`scipy.stats.qmc.PoissonDisk` runs it with ``hypersphere="volume"`` to
:meth:`fill_space`, with ``POISSON_CANDIDATES`` = 6 candidates per active point, seeded
with the caller's generator (6 instead of scipy's 30 leaves a slightly less saturated,
equally valid sample at a fifth of the cost).  :func:`poisson_disk_fill` replays scipy's
draws and tests on plain floats: the same points, bit for bit, without scipy's
per-candidate numpy calls (the bulk of a forest reset's cost).
Such a sample of radius ``r`` (the least centre distance) has
``density * r**2 = POISSON_PACKING`` = 0.486 (measured over seeds at 2.75 m and 3.5 m
spacing, boundary effects of these rectangles included; ``tests/test_scenes.py`` checks
it), so a requested
``density`` [trees/m^2] sets ``r = sqrt(POISSON_PACKING / density)``.  The nominal tree
spacing is ``spacing = 1 / sqrt(density)`` (the side of the square of ground per tree, as
foresters quote stem spacing): the default 3.5 m gives 0.082 trees/m^2, ``r`` = 2.44 m and
a mean nearest-neighbour distance of 2.87 m; 2.75 m gives ``r`` = 1.92 m, 2.23 m.

Sizes.  Radii (clipped log-normal) and heights (uniform) are quantiles at a randomly
permuted low-discrepancy point set (:func:`stratified_unit_samples`): the distribution is
the intended one, and how many trunks of each quantised size a forest has depends only on
its number of trees, so the world's body pool saturates after a few resets.

Size quantisation (the world pools one collision shape per distinct ``(kind, size)``):
cylinder radii are multiples of :data:`RADIUS_STEP` (0.05 m), cylinder heights multiples
of :data:`TRUNK_HEIGHT_STEP` (1 m, a multiple of the 0.5 m grid :data:`LENGTH_STEP`),
sphere radii multiples of :data:`SPHERE_STEP` (0.5 m).  A forest therefore uses at most
7 radii x 9 heights = 63 trunk shapes plus one undergrowth sphere, whatever the seed
(:func:`forest_size_catalogue`).

Obstacle counts with the defaults (80 m x 34 m of forest): 214-227 trunks at 3.5 m
spacing (HuntForest-v0), 341-364 at 2.75 m (HuntTraverse-v0), plus ``undergrowth`` (10 %)
times as many bushes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import gammainc, ndtri
from scipy.stats import qmc

from hunt_env.scenes.base import Obstacle, Scene
from hunt_env.scenes.targets import place_ahead, stationary_target
from hunt_env.validation import check_in_range, check_pair

__all__ = [
    "RADIUS_STEP",
    "LENGTH_STEP",
    "SPHERE_STEP",
    "TRUNK_HEIGHT_STEP",
    "TRUNK_RADIUS_LIMITS",
    "POISSON_PACKING",
    "UNDERGROWTH_RADIUS",
    "quantise",
    "poisson_radius",
    "poisson_disk_fill",
    "sample_tree_positions",
    "stratified_unit_samples",
    "trunk_radius_quantiles",
    "ForestConfig",
    "FOREST_SEARCH",
    "FOREST_TRAVERSE",
    "make_forest",
    "forest_size_catalogue",
]

#: Quantisation grid of obstacle sizes [m], shared by every generator.
RADIUS_STEP = 0.05  # cylinder radii
LENGTH_STEP = 0.5  # cylinder heights and box half extents
SPHERE_STEP = 0.5  # sphere radii
TRUNK_HEIGHT_STEP = 1.0  # trunk heights: a coarser multiple of LENGTH_STEP, fewer shapes

#: Trunk radii are clipped to this range [m] (inclusive).
TRUNK_RADIUS_LIMITS = (0.10, 0.40)

#: ``density * r**2`` of a saturated 2-D PoissonDisk sample of radius ``r`` (measured).
POISSON_PACKING = 0.486

#: Candidates per active point in Bridson's algorithm (scipy's default is 30).
POISSON_CANDIDATES = 6

#: Radius of an undergrowth bush [m] (one shape).
UNDERGROWTH_RADIUS = 0.5
#: Gap from a bush's centre to its host trunk's surface [m] and height of its centre [m].
BUSH_GAP_RANGE = (0.3, 1.0)
BUSH_HEIGHT_RANGE = (0.5, 1.5)

#: Hard cap on the expected number of trunks (render time grows with it).
MAX_TRUNKS = 800


def quantise(value, step: float):
    """Round ``value`` (scalar or array) to the nearest multiple of ``step``.

    The result is rounded to 1e-6 m, so equal multiples compare equal as floats and pool
    to one shape.
    """
    return np.round(np.round(np.asarray(value, dtype=float) / step) * step, 6)


def poisson_radius(density: float) -> float:
    """Poisson-disk radius [m] whose saturated sample has ``density`` points per m^2."""
    return math.sqrt(POISSON_PACKING / density)


def sample_tree_positions(rng: np.random.Generator, density: float, x_range, y_range) -> np.ndarray:
    """Tree centres ``(N, 2)`` in W [m]: saturated Poisson disk over the rectangle.

    With few candidates Bridson's algorithm can die out early (every candidate around
    the first points rejected); such a sample, under 80 % of the expected count, is
    redrawn from the same generator, so the result stays a function of the seed.
    """
    expected = density * (x_range[1] - x_range[0]) * (y_range[1] - y_range[0])
    for _ in range(20):
        # The engine is built for its generator (spawned from ``rng``, as scipy does) and
        # its grid geometry; poisson_disk_fill runs its fill_space.
        engine = qmc.PoissonDisk(
            2,
            radius=poisson_radius(density),
            hypersphere="volume",
            ncandidates=POISSON_CANDIDATES,
            rng=rng,
            l_bounds=[x_range[0], y_range[0]],
            u_bounds=[x_range[1], y_range[1]],
        )
        points = poisson_disk_fill(engine)
        if len(points) >= 0.8 * expected:
            return points
    raise RuntimeError(f"Poisson-disk sampling kept dying out (density {density}); this is a bug")


def poisson_disk_fill(engine: qmc.PoissonDisk) -> np.ndarray:
    """``engine.fill_space()`` of a fresh 2-D ``hypersphere="volume"`` engine, bit for bit.

    Bridson's algorithm exactly as scipy 1.17 runs it (``tests/test_scenes.py`` compares
    it with the installed scipy): the same draws from ``engine.rng`` in the same order (the
    first point, then per active point its index and ``ncandidates`` normals mapped
    uniformly into the disk of radius ``2 r`` around it), the same float32 background grid
    of cell ``r / sqrt(2)`` holding one point per cell and the same tests (inside the
    bounds inclusive, the candidate's cell empty, no grid point within ``r`` in the 5 x 5
    cells around it).  Only the per-candidate tests run on Python floats instead of small
    numpy arrays.

    :param engine: an unused ``PoissonDisk(2, hypersphere="volume", ...)``.
    :return: the points ``(N, 2)`` in the engine's bounds [m], in the order drawn.
    """
    if engine.d != 2 or engine.radius_factor != 2 or engine.num_generated or engine.sample_pool:
        raise ValueError("poisson_disk_fill needs an unused 2-D PoissonDisk with hypersphere='volume'")
    rng = engine.rng
    lx, ly = (float(v) for v in engine.l_bounds)
    ux, uy = (float(v) for v in engine.u_bounds)
    cell = float(engine.cell_size)
    nx, ny = (int(v) for v in engine.grid_size)
    r2 = float(engine.radius_squared)
    reach = engine.radius * engine.radius_factor
    n_candidates = int(engine.ncandidates)
    # The grid, row-major (cell i, j at i * ny + j): a cell's point as float32 values, or None.
    grid: list[tuple[float, float] | None] = [None] * (nx * ny)
    pool: list[np.ndarray] = []
    drawn: list[np.ndarray] = []

    def add(point: np.ndarray, x: float, y: float) -> None:
        pool.append(point)
        drawn.append(point)
        grid[int((x - lx) / cell) * ny + int((y - ly) / cell)] = (float(np.float32(x)), float(np.float32(y)))

    first = rng.uniform(engine.l_bounds, engine.u_bounds)
    add(first, float(first[0]), float(first[1]))
    while pool:
        center = pool.pop(int(rng.integers(len(pool))))
        # scipy's _hypersphere_volume_sample (np.tile and np.sum there: the same values)
        x = rng.standard_normal(size=(n_candidates, 2))
        ssq = np.add.reduce(x**2, axis=1)
        fr = reach * gammainc(1.0, ssq / 2) ** 0.5 / np.sqrt(ssq)
        candidates = center + x * fr[:, None]
        for k, (cx, cy) in enumerate(candidates.tolist()):
            if not (lx <= cx <= ux and ly <= cy <= uy):
                continue
            i, j = int((cx - lx) / cell), int((cy - ly) / cell)
            if not (i < nx and j < ny):  # scipy's grid lookup raises here
                raise IndexError(f"Poisson-disk candidate ({cx}, {cy}) falls outside the grid")
            if grid[i * ny + j] is not None:
                continue
            j0, j1 = max(j - 2, 0), min(j + 3, ny)
            crowded = False
            for a in range(max(i - 2, 0), min(i + 3, nx)):
                for q in grid[a * ny + j0 : a * ny + j1]:
                    if q is not None:
                        dx, dy = cx - q[0], cy - q[1]
                        if dx * dx + dy * dy < r2:
                            crowded = True
                            break
                if crowded:
                    break
            if not crowded:
                add(candidates[k], cx, cy)
    return np.array(drawn)


def stratified_unit_samples(rng: np.random.Generator, n: int, dims: int) -> np.ndarray:
    """``(n, dims)`` points in (0, 1): a low-discrepancy set, randomly permuted.

    Roberts' R_d sequence (``frac(0.5 + i * alpha)``, ``alpha_k = g**-(k+1)`` with
    ``g**(dims+1) = g + 1``).  The set depends only on ``n``; ``rng`` only decides which
    tree gets which point.  Sizes drawn as quantiles at these points follow the intended
    distribution while the count of each quantised size depends only on ``n``, so the
    world's body pool stops growing after a few resets (i.i.d. sizes keep adding bodies
    for the rare sizes' record counts).
    """
    g = 2.0
    for _ in range(60):  # fixed point of g = (1 + g)**(1 / (dims + 1))
        g = (1.0 + g) ** (1.0 / (dims + 1))
    alpha = g ** -np.arange(1, dims + 1)
    points = np.mod(0.5 + np.arange(1, n + 1)[:, None] * alpha[None, :], 1.0)
    return points[rng.permutation(n)]


def trunk_radius_quantiles(u: np.ndarray, median: float, sigma: float) -> np.ndarray:
    """Clipped log-normal trunk radii [m] at probabilities ``u``, quantised to :data:`RADIUS_STEP`."""
    raw = median * np.exp(sigma * ndtri(np.clip(u, 1e-9, 1 - 1e-9)))
    lo, hi = TRUNK_RADIUS_LIMITS
    return np.clip(quantise(np.clip(raw, lo, hi), RADIUS_STEP), lo, hi)


@dataclass(frozen=True)
class ForestConfig:
    """A below-canopy forest ahead of the take-off point (defaults: the paper's Forest Search).

    All lengths in metres, angles in radians, in W (x east, y north, z up).
    """

    #: Trees per m^2; 1 / 3.5^2 (3.5 m nominal spacing). HuntTraverse-v0 uses 1 / 2.75^2.
    density: float = 1.0 / 3.5**2
    #: Extent of the forest along x [m] (the start is at x = 0).
    x_range: tuple[float, float] = (-10.0, 70.0)
    #: Half width of the forest across y [m] (it spans -half_width .. +half_width).
    half_width: float = 17.0
    #: Median of the clipped log-normal trunk radius [m].
    trunk_radius_median: float = 0.2
    #: Log-normal sigma of the trunk radius (dimensionless).
    trunk_radius_sigma: float = 0.35
    #: Trunk heights are uniform in this range [m] (the canopy above is not modelled).
    trunk_height_range: tuple[float, float] = (12.0, 20.0)
    #: Bushes (spheres of 0.5 m radius, centres 0.5-1.5 m up) per tree, placed beside trunks.
    undergrowth: float = 0.1
    #: Radius [m] around the start that no trunk surface or bush enters.
    clear_radius: float = 3.0
    #: Loiter altitude [m]: the vehicle starts hovering at (0, 0, altitude).
    altitude: float = 2.0
    #: Leaving above this height ends the episode [m] (must be below the shortest trunk).
    ceiling: float = 8.0
    #: Margin of the episode bounds around the forest [m].
    bounds_margin: float = 2.0
    #: Target distance from the start [m] (HuntForest-v0's mannequin).
    target_distance_range: tuple[float, float] = (25.0, 40.0)
    #: Largest bearing of the target off +x [rad] (25 deg).
    target_max_bearing: float = math.radians(25.0)
    #: Least horizontal distance from the target centre to any trunk or bush surface [m].
    target_clearance: float = 1.5
    #: Without a target: distance along +x that counts as success [m] (HuntTraverse-v0).
    goal_distance: float = 60.0

    def __post_init__(self):
        check_in_range("density", self.density, 0.01, 0.25)
        check_pair("x_range", self.x_range, -100.0, 500.0)
        if not self.x_range[0] <= -self.clear_radius or self.x_range[1] < 20.0:
            raise ValueError(f"x_range must contain [-clear_radius, 20] m, got {self.x_range!r}")
        check_in_range("half_width", self.half_width, 5.0, 200.0)
        expected = self.density * (self.x_range[1] - self.x_range[0]) * 2 * self.half_width
        if expected > MAX_TRUNKS:
            raise ValueError(
                f"density {self.density!r} over a {self.x_range!r} x +-{self.half_width!r} m forest gives "
                f"~{expected:.0f} trunks; density * area must be <= {MAX_TRUNKS}"
            )
        check_in_range("trunk_radius_median", self.trunk_radius_median, *TRUNK_RADIUS_LIMITS)
        check_in_range("trunk_radius_sigma", self.trunk_radius_sigma, 0.0, 1.0)
        check_pair("trunk_height_range", self.trunk_height_range, 3.0, 40.0)
        check_in_range("undergrowth", self.undergrowth, 0.0, 1.0)
        check_in_range("clear_radius", self.clear_radius, 0.0, 10.0)
        check_in_range("altitude", self.altitude, 0.5, 10.0)
        if not self.altitude < self.ceiling < self.trunk_height_range[0]:
            raise ValueError(
                f"ceiling must be in (altitude, trunk_height_range[0]) = ({self.altitude}, "
                f"{self.trunk_height_range[0]}) m, got {self.ceiling!r}"
            )
        check_in_range("bounds_margin", self.bounds_margin, 0.0, 50.0)
        check_pair("target_distance_range", self.target_distance_range, 3.0, self.x_range[1])
        check_in_range("target_max_bearing", self.target_max_bearing, 0.0, math.pi / 2)
        if self.target_distance_range[1] * math.sin(self.target_max_bearing) > self.half_width:
            raise ValueError(
                f"target_max_bearing {self.target_max_bearing!r} rad at {self.target_distance_range[1]} m "
                f"leaves the forest's half_width {self.half_width} m"
            )
        check_in_range("target_clearance", self.target_clearance, 0.0, 5.0)
        check_in_range("goal_distance", self.goal_distance, 1.0, self.x_range[1])

    @property
    def spacing(self) -> float:
        """Nominal tree spacing ``1 / sqrt(density)`` [m]."""
        return 1.0 / math.sqrt(self.density)


#: HuntForest-v0's forest (3.5 m spacing, a mannequin 25-40 m ahead).
FOREST_SEARCH = ForestConfig()
#: HuntTraverse-v0's denser forest (2.75 m spacing, goal 60 m along +x).
FOREST_TRAVERSE = ForestConfig(density=1.0 / 2.75**2)


def _trunk_heights(u: np.ndarray, height_range) -> np.ndarray:
    """Trunk heights [m] uniform over ``height_range`` at probabilities ``u``, quantised."""
    lo, hi = height_range
    # quantise inside the range so that no height falls outside it
    lo_q = math.ceil(lo / TRUNK_HEIGHT_STEP - 1e-9) * TRUNK_HEIGHT_STEP
    hi_q = max(lo_q, math.floor(hi / TRUNK_HEIGHT_STEP + 1e-9) * TRUNK_HEIGHT_STEP)
    return np.clip(quantise(lo + (hi - lo) * u, TRUNK_HEIGHT_STEP), lo_q, hi_q)


def _surface_distance(p_xy: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> float:
    """Least horizontal distance from ``p_xy`` to the surfaces of vertical circles [m]."""
    if len(centres) == 0:
        return math.inf
    return float(np.min(np.hypot(*(centres - p_xy).T) - radii))


def _undergrowth(rng, c: ForestConfig, centres: np.ndarray, radii: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bush centres ``(M, 2)`` and heights ``(M,)`` [m]: beside randomly chosen trunks, at
    low-branch height, inside the forest and outside the take-off zone."""
    n_bush = int(round(c.undergrowth * len(centres)))
    hosts = rng.choice(len(centres), size=n_bush, replace=False) if n_bush else np.zeros(0, dtype=int)
    angle = rng.uniform(-math.pi, math.pi, n_bush)
    gap = rng.uniform(*BUSH_GAP_RANGE, n_bush)
    reach = radii[hosts] + gap
    bushes = centres[hosts] + reach[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    bush_z = rng.uniform(*BUSH_HEIGHT_RANGE, n_bush)
    inside = (
        (np.hypot(bushes[:, 0], bushes[:, 1]) >= c.clear_radius + UNDERGROWTH_RADIUS)
        & (bushes[:, 0] >= c.x_range[0])
        & (bushes[:, 0] <= c.x_range[1])
        & (np.abs(bushes[:, 1]) <= c.half_width)
    )
    return bushes[inside], bush_z[inside]


def _clear_of_trees(c: ForestConfig, centres: np.ndarray, radii: np.ndarray, bushes: np.ndarray):
    """``is_free(p_xy, yaw)``: at least ``target_clearance`` from every trunk and bush surface."""

    def is_free(p_xy, _yaw):
        return (
            _surface_distance(p_xy, centres, radii) >= c.target_clearance
            and _surface_distance(p_xy, bushes, np.full(len(bushes), UNDERGROWTH_RADIUS)) >= c.target_clearance
        )

    return is_free


def make_forest(
    rng: np.random.Generator, config: ForestConfig = FOREST_SEARCH, target_kind: str | None = None
) -> Scene:
    """Generate a forest scene (pure data, no PyBullet).

    :param rng: the only source of randomness; same generator state, same scene.
    :param config: forest parameters.
    :param target_kind: ``"mannequin"`` (HuntForest-v0): a standing mannequin 25-40 m
        ahead within +-25 deg of +x, at least ``target_clearance`` from every trunk and
        bush; ``None`` (HuntTraverse-v0): no target, ``meta["goal_distance"]`` set.
    :return: the :class:`Scene`; ``meta`` holds ``name``, ``density``, ``spacing``,
        ``poisson_radius``, ``n_trunks``, ``n_undergrowth``, ``clear_radius`` and, without
        a target, ``goal_distance``.
    """
    if target_kind not in (None, "mannequin"):
        raise ValueError(f"make_forest target_kind must be 'mannequin' or None, got {target_kind!r}")
    c = config
    y_range = (-c.half_width, c.half_width)
    centres = sample_tree_positions(rng, c.density, c.x_range, y_range)
    u = stratified_unit_samples(rng, len(centres), 2)
    radii = trunk_radius_quantiles(u[:, 0], c.trunk_radius_median, c.trunk_radius_sigma)
    heights = _trunk_heights(u[:, 1], c.trunk_height_range)

    # take-off zone: no trunk surface within clear_radius of the start
    keep = np.hypot(centres[:, 0], centres[:, 1]) >= c.clear_radius + radii
    centres, radii, heights = centres[keep], radii[keep], heights[keep]

    bushes, bush_z = _undergrowth(rng, c, centres, radii)
    target = None
    if target_kind is not None:
        p_xy, yaw, found = place_ahead(
            rng, c.target_distance_range, c.target_max_bearing, _clear_of_trees(c, centres, radii, bushes)
        )
        if not found:
            # no natural gap: cut a clearing around the sampled spot
            d_trunk = np.hypot(*(centres - p_xy).T) - radii
            keep = d_trunk >= c.target_clearance
            centres, radii, heights = centres[keep], radii[keep], heights[keep]
            d_bush = np.hypot(*(bushes - p_xy).T) - UNDERGROWTH_RADIUS
            bushes, bush_z = bushes[d_bush >= c.target_clearance], bush_z[d_bush >= c.target_clearance]
        target = stationary_target(target_kind, p_xy, yaw)

    obstacles = [
        Obstacle("cylinder", (float(x), float(y), float(h / 2)), (float(r), float(h)))
        for (x, y), r, h in zip(centres, radii, heights)
    ]
    obstacles += [
        Obstacle("sphere", (float(x), float(y), float(z)), (UNDERGROWTH_RADIUS,)) for (x, y), z in zip(bushes, bush_z)
    ]
    m = c.bounds_margin
    meta = {
        "name": "forest_search" if target_kind is not None else "forest_traverse",
        "density": c.density,
        "spacing": c.spacing,
        "poisson_radius": poisson_radius(c.density),
        "n_trunks": len(centres),
        "n_undergrowth": len(bushes),
        "clear_radius": c.clear_radius,
        "altitude": c.altitude,
        "forest_area": (c.x_range[0], c.x_range[1], -c.half_width, c.half_width),
    }
    if target_kind is None:
        meta["goal_distance"] = c.goal_distance
    return Scene(
        obstacles=tuple(obstacles),
        bounds=(c.x_range[0] - m, c.x_range[1] + m, -c.half_width - m, c.half_width + m),
        start=(0.0, 0.0, c.altitude),
        start_yaw=0.0,
        target=target,
        ceiling=c.ceiling,
        meta=meta,
    )


def forest_size_catalogue(config: ForestConfig = FOREST_SEARCH) -> frozenset:
    """Every ``(kind, size)`` key :func:`make_forest` can emit with ``config``."""
    lo, hi = TRUNK_RADIUS_LIMITS
    radii = quantise(np.arange(lo, hi + 1e-9, RADIUS_STEP), RADIUS_STEP)
    h_lo = math.ceil(config.trunk_height_range[0] / TRUNK_HEIGHT_STEP - 1e-9) * TRUNK_HEIGHT_STEP
    h_hi = max(h_lo, math.floor(config.trunk_height_range[1] / TRUNK_HEIGHT_STEP + 1e-9) * TRUNK_HEIGHT_STEP)
    heights = quantise(np.arange(h_lo, h_hi + 1e-9, TRUNK_HEIGHT_STEP), TRUNK_HEIGHT_STEP)
    keys = {("cylinder", (float(r), float(h))) for r in radii for h in heights}
    keys.add(("sphere", (UNDERGROWTH_RADIUS,)))
    return frozenset(keys)
