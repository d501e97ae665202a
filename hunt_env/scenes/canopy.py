"""Seeded canopy-to-city transition flight: HuntCanopy-v0 (no target).

The paper's second loitering experiment: the vehicle starts hovering at ``(0, 0, 12 m)``
heading +x, flies over a forest canopy for the first ~80 m and then over city blocks for
the next ~120 m; success is ``meta["goal_distance"]`` (150 m) along +x.

Forest: trees placed like :mod:`hunt_env.scenes.forest` (saturated Poisson disk, same
density-radius relation) with a trunk (vertical cylinder) topped by a crown (sphere,
radius 1.5-3 m, centre 6-10 m up; the trunk reaches the crown centre). City: the block
generator of :mod:`hunt_env.scenes.city` (no container compound), its first north-south
street along the forest edge and an east-west street on the flight line ``y = 0``.
Along the flight corridor (``|y| <= corridor_half_width``, 5 m, over the whole scene)
every crown and roof stays at or below ``corridor_max_height`` (9.5 m): level flight at
12 m there is obstacle-free.

Size quantisation (the world pools one collision shape per distinct ``(kind, size)``):
trunk radii are multiples of 0.05 m, trunk heights (= crown centre heights) whole metres,
crown radii multiples of 0.5 m, buildings as in :mod:`hunt_env.scenes.city`: at most
7 x 5 trunk shapes + 4 crown shapes + 144 building shapes (:func:`canopy_size_catalogue`).

Obstacle counts with the defaults, over 30 seeds: 169-183 trees (a trunk and a crown
each: 340-370 bodies) and 12-24 buildings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hunt_env.scenes.base import Obstacle, Scene
from hunt_env.scenes.city import CityBlockConfig, Corridor, make_city_blocks, urban_size_catalogue
from hunt_env.scenes.forest import (
    RADIUS_STEP,
    SPHERE_STEP,
    TRUNK_HEIGHT_STEP,
    TRUNK_RADIUS_LIMITS,
    poisson_radius,
    quantise,
    sample_tree_positions,
    stratified_unit_samples,
    trunk_radius_quantiles,
)
from hunt_env.validation import check_in_range, check_pair

__all__ = ["CanopyConfig", "make_canopy", "canopy_size_catalogue"]


@dataclass(frozen=True)
class CanopyConfig:
    """Forest canopy then city blocks along +x (the paper's transition flight).

    Lengths in metres, in W.
    """

    #: Extent of the forest along x [m]; the city starts at its end.
    forest_x_range: tuple[float, float] = (-10.0, 80.0)
    #: Length of the city along x after the forest [m].
    city_length: float = 120.0
    #: Half width of the forest across y [m].
    forest_half_width: float = 25.0
    #: Half width of the city across y [m] (at least one block row each side of y = 0).
    city_half_width: float = 45.0
    #: Trees per m^2 (1 / 5^2: 5 m spacing, crowns touching).
    density: float = 1.0 / 5.0**2
    #: Median of the clipped log-normal trunk radius [m].
    trunk_radius_median: float = 0.25
    #: Log-normal sigma of the trunk radius.
    trunk_radius_sigma: float = 0.3
    #: Crown sphere radii [m] (multiples of 0.5 m).
    crown_radius_range: tuple[float, float] = (1.5, 3.0)
    #: Crown centre heights [m] (whole metres).
    crown_height_range: tuple[float, float] = (6.0, 10.0)
    #: Street grid and buildings of the city part.
    blocks: CityBlockConfig = field(default_factory=CityBlockConfig)
    #: Loiter altitude [m]: the vehicle starts hovering at (0, 0, altitude).
    altitude: float = 12.0
    #: Half width of the low-airspace corridor along y = 0 [m] ...
    corridor_half_width: float = 5.0
    #: ... in which no crown or roof rises above this [m].
    corridor_max_height: float = 9.5
    #: Distance along +x that counts as success [m].
    goal_distance: float = 150.0
    #: Leaving above this height ends the episode [m].
    ceiling: float = 45.0
    #: Margin of the episode bounds around the scene [m].
    bounds_margin: float = 5.0

    def __post_init__(self):
        check_pair("forest_x_range", self.forest_x_range, -100.0, 500.0)
        if not (self.forest_x_range[0] <= 0.0 and self.forest_x_range[1] >= 20.0):
            raise ValueError(f"forest_x_range must contain [0, 20] m, got {self.forest_x_range!r}")
        check_in_range("city_length", self.city_length, 50.0, 500.0)
        check_in_range("forest_half_width", self.forest_half_width, 5.0, 100.0)
        check_in_range("city_half_width", self.city_half_width, 30.0, 200.0)
        check_in_range("density", self.density, 0.005, 0.08)
        expected = self.density * (self.forest_x_range[1] - self.forest_x_range[0]) * 2 * self.forest_half_width
        if expected > 400:
            raise ValueError(f"density {self.density!r} gives ~{expected:.0f} trees; density * area must be <= 400")
        check_in_range("trunk_radius_median", self.trunk_radius_median, *TRUNK_RADIUS_LIMITS)
        check_in_range("trunk_radius_sigma", self.trunk_radius_sigma, 0.0, 1.0)
        check_pair("crown_radius_range", self.crown_radius_range, 0.5, 5.0)
        check_pair("crown_height_range", self.crown_height_range, 3.0, 30.0)
        if self.crown_height_range[0] < self.crown_radius_range[1] + 1.0:
            raise ValueError(
                f"crown_height_range[0] must be >= crown_radius_range[1] + 1 = {self.crown_radius_range[1] + 1.0} m "
                f"(crowns clear of the ground), got {self.crown_height_range!r}"
            )
        if not isinstance(self.blocks, CityBlockConfig):
            raise ValueError(f"blocks must be a CityBlockConfig, got {type(self.blocks).__name__}")
        check_in_range("altitude", self.altitude, 2.0, 50.0)
        check_in_range("corridor_half_width", self.corridor_half_width, 0.0, 20.0)
        check_in_range("corridor_max_height", self.corridor_max_height, 0.0, self.altitude)
        if self.corridor_max_height < 2 * self.crown_radius_range[1] + 2.0:
            raise ValueError(
                f"corridor_max_height must be >= 2 * crown_radius_range[1] + 2 = "
                f"{2 * self.crown_radius_range[1] + 2.0} m (lowered crowns stay off the ground), "
                f"got {self.corridor_max_height!r}"
            )
        x_end = self.forest_x_range[1] + self.city_length
        check_in_range("goal_distance", self.goal_distance, 1.0, x_end)
        if not self.altitude < self.ceiling <= 200.0:
            raise ValueError(f"ceiling must be in (altitude={self.altitude}, 200] m, got {self.ceiling!r}")
        check_in_range("bounds_margin", self.bounds_margin, 0.0, 50.0)

    @property
    def city_x_range(self) -> tuple[float, float]:
        return (self.forest_x_range[1], self.forest_x_range[1] + self.city_length)


def _grid_values(lo: float, hi: float, step: float) -> np.ndarray:
    """Multiples of ``step`` inside ``[lo, hi]``."""
    a = math.ceil(lo / step - 1e-9)
    b = math.floor(hi / step + 1e-9)
    return quantise(np.arange(a, max(a, b) + 1) * step, step)


def _lowered_crown_height(config: CanopyConfig, crown_radius: float) -> float:
    """Highest crown centre [m] on the height grid whose top stays <= corridor_max_height."""
    z = math.floor((config.corridor_max_height - crown_radius) / TRUNK_HEIGHT_STEP + 1e-9) * TRUNK_HEIGHT_STEP
    return float(quantise(z, TRUNK_HEIGHT_STEP))


def make_canopy(rng: np.random.Generator, config: CanopyConfig = CanopyConfig()) -> Scene:
    """Generate the canopy-to-city scene (pure data, no PyBullet).

    :param rng: the only source of randomness; same generator state, same scene.
    :return: the :class:`Scene` (no target); ``meta`` holds ``name``, ``density``,
        ``n_trees``, ``n_buildings``, ``forest_x_range``, ``city_x_range``, ``corridor``
        ``(x0, x1, half_width, max_height)``, ``streets``, ``altitude``, ``goal_distance``.
    """
    c = config
    x0, x_forest_end = c.forest_x_range
    x_end = x_forest_end + c.city_length
    corridor = Corridor(x0, x_end, c.corridor_half_width, c.corridor_max_height)

    # forest: crowns stay behind the forest edge
    r_max = c.crown_radius_range[1]
    xy = sample_tree_positions(rng, c.density, (x0, x_forest_end - r_max), (-c.forest_half_width, c.forest_half_width))
    n = len(xy)
    # stratified sizes (see hunt_env.scenes.forest): per-shape counts depend only on n
    u = stratified_unit_samples(rng, n, 3)
    trunk_r = trunk_radius_quantiles(u[:, 0], c.trunk_radius_median, c.trunk_radius_sigma)
    radii_grid = _grid_values(*c.crown_radius_range, SPHERE_STEP)
    heights_grid = _grid_values(*c.crown_height_range, TRUNK_HEIGHT_STEP)
    crown_r = radii_grid[np.minimum((u[:, 1] * len(radii_grid)).astype(int), len(radii_grid) - 1)]
    crown_z = heights_grid[np.minimum((u[:, 2] * len(heights_grid)).astype(int), len(heights_grid) - 1)]
    # crowns reaching into the corridor are lowered until their top clears it
    in_corridor = np.abs(xy[:, 1]) - crown_r <= c.corridor_half_width
    highest_allowed = np.array([_lowered_crown_height(c, rc) for rc in crown_r]).reshape(-1)
    crown_z = quantise(np.where(in_corridor, np.minimum(crown_z, highest_allowed), crown_z), TRUNK_HEIGHT_STEP)

    obstacles = []
    for (x, y), rt, rc, zc in zip(xy, trunk_r, crown_r, crown_z):
        obstacles.append(Obstacle("cylinder", (float(x), float(y), float(zc / 2)), (float(rt), float(zc))))
        obstacles.append(Obstacle("sphere", (float(x), float(y), float(zc)), (float(rc),)))

    city = make_city_blocks(rng, c.blocks, c.city_x_range, (-c.city_half_width, c.city_half_width), corridor=corridor)
    obstacles += city.obstacles

    half_width = max(c.forest_half_width, c.city_half_width)
    m = c.bounds_margin
    meta = {
        "name": "canopy_transition",
        "density": c.density,
        "spacing": 1.0 / math.sqrt(c.density),
        "poisson_radius": poisson_radius(c.density),
        "n_trees": n,
        "n_buildings": len(city.obstacles),
        "forest_x_range": c.forest_x_range,
        "city_x_range": c.city_x_range,
        "corridor": (corridor.x0, corridor.x1, corridor.half_width, corridor.max_height),
        "streets": city.grid,
        "altitude": c.altitude,
        "goal_distance": c.goal_distance,
    }
    return Scene(
        obstacles=tuple(obstacles),
        bounds=(x0 - m, x_end + m, -half_width - m, half_width + m),
        start=(0.0, 0.0, c.altitude),
        start_yaw=0.0,
        target=None,
        ceiling=c.ceiling,
        meta=meta,
    )


def canopy_size_catalogue(config: CanopyConfig = CanopyConfig()) -> frozenset:
    """Every ``(kind, size)`` key :func:`make_canopy` can emit with ``config``."""
    lo, hi = TRUNK_RADIUS_LIMITS
    radii = quantise(np.arange(lo, hi + 1e-9, RADIUS_STEP), RADIUS_STEP)
    crowns = _grid_values(*config.crown_radius_range, SPHERE_STEP)
    h_grid = _grid_values(*config.crown_height_range, TRUNK_HEIGHT_STEP)
    lowered = [_lowered_crown_height(config, rc) for rc in crowns]
    heights = {float(h) for h in h_grid} | {float(min(z, h_grid[-1])) for z in lowered}
    keys = {("cylinder", (float(r), h)) for r in radii for h in heights}
    keys |= {("sphere", (float(rc),)) for rc in crowns}
    return frozenset(keys | urban_size_catalogue(config.blocks, containers=False))
