"""Seeded city scenes: HuntUrban-v0 (a car wreck) and HuntPursuit-v0 (an ATV).

The vehicle starts hovering at ``(0, 0, altitude)`` (12 m, the paper's urban missions)
above an east-west street centred on ``y = 0`` and flies +x along it, over the city
blocks of :mod:`hunt_env.scenes.city`.  One block beside the flight street
(``compound_blocks``) is a container compound, up to 30 m deep, aisles of 3-5 m between
rows.  Within the flight corridor (``|y| <= corridor_half_width`` for ``x <=
corridor_length``) nothing rises above ``corridor_max_height`` (9 m), so loitering at 12 m
along the street is feasible; taller buildings (up to 30 m) stand off the corridor.

Obstacle counts with the defaults (200 m x 200 m), over 50 seeds: 31-82 buildings
(mean 56; 8-31 of them above 12 m) and 14-62 container boxes (mean 31), at most ~115 boxes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hunt_env.scenes.base import TARGET_KINDS, Scene, Target
from hunt_env.scenes.city import CONTAINER_20FT, CONTAINER_40FT, CityBlockConfig, CityLayout, Corridor, make_city_blocks
from hunt_env.scenes.targets import AtvPathConfig, make_atv_path, place_ahead, stationary_target
from hunt_env.validation import check_in_range, check_pair

__all__ = ["UrbanConfig", "make_urban"]


@dataclass(frozen=True)
class UrbanConfig:
    """A city at the paper's urban-mission scale (loiter at 12 m, 5 m/s).

    Lengths in metres, angles in radians, in W.
    """

    #: Street grid and buildings.
    blocks: CityBlockConfig = field(default_factory=CityBlockConfig)
    #: Extent of the city along x [m] (the start is at x = 0).
    x_range: tuple[float, float] = (-20.0, 180.0)
    #: Half width of the city across y [m].
    half_width: float = 100.0
    #: Loiter altitude [m]: the vehicle starts hovering at (0, 0, altitude).
    altitude: float = 12.0
    #: Leaving above this height ends the episode [m] (above the tallest roof).
    ceiling: float = 45.0
    #: Margin of the episode bounds around the city [m].
    bounds_margin: float = 5.0
    #: The low-airspace corridor along the flight line: from x_range[0] to this x [m] ...
    corridor_length: float = 100.0
    #: ... within |y| <= this [m] ...
    corridor_half_width: float = 8.0
    #: ... holds nothing taller than this [m].
    corridor_max_height: float = 9.0
    #: Number of blocks beside the flight street that are container compounds.
    compound_blocks: int = 1
    #: Centre x of the compound block lies in this range [m].
    compound_x_range: tuple[float, float] = (10.0, 120.0)
    #: A compound fills its block up to this far from the flight street [m].
    compound_depth: float = 30.0
    #: Aisle width between container rows [m].
    aisle_range: tuple[float, float] = (3.0, 5.0)
    #: HuntUrban-v0: the car wreckage's distance from the start [m] ...
    car_distance_range: tuple[float, float] = (35.0, 70.0)
    #: ... and its largest bearing off +x [rad] (15 deg).
    car_max_bearing: float = math.radians(15.0)
    #: HuntPursuit-v0: the ATV starts this far ahead on the flight street [m].
    atv_start_range: tuple[float, float] = (20.0, 30.0)
    #: HuntPursuit-v0: the ATV's drive.
    atv: AtvPathConfig = field(default_factory=AtvPathConfig)
    #: Without a target: distance along +x that counts as success [m].
    goal_distance: float = 100.0

    def __post_init__(self):
        if not isinstance(self.blocks, CityBlockConfig):
            raise ValueError(f"blocks must be a CityBlockConfig, got {type(self.blocks).__name__}")
        if not isinstance(self.atv, AtvPathConfig):
            raise ValueError(f"atv must be an AtvPathConfig, got {type(self.atv).__name__}")
        check_pair("x_range", self.x_range, -200.0, 1000.0)
        if not (self.x_range[0] <= -5.0 and self.x_range[1] >= 100.0):
            raise ValueError(f"x_range must contain [-5, 100] m, got {self.x_range!r}")
        check_in_range("half_width", self.half_width, 30.0, 500.0)
        check_in_range("altitude", self.altitude, 2.0, 50.0)
        if not self.altitude < self.ceiling <= 200.0:
            raise ValueError(f"ceiling must be in (altitude={self.altitude}, 200] m, got {self.ceiling!r}")
        check_in_range("bounds_margin", self.bounds_margin, 0.0, 50.0)
        check_in_range("corridor_length", self.corridor_length, 0.0, self.x_range[1])
        check_in_range("corridor_half_width", self.corridor_half_width, 0.0, 50.0)
        check_in_range("corridor_max_height", self.corridor_max_height, 0.0, self.altitude)
        if not isinstance(self.compound_blocks, int) or not 0 <= self.compound_blocks <= 4:
            raise ValueError(f"compound_blocks must be an int in [0, 4], got {self.compound_blocks!r}")
        check_pair("compound_x_range", self.compound_x_range, self.x_range[0], self.x_range[1])
        check_in_range("compound_depth", self.compound_depth, 10.0, 100.0)
        check_pair("aisle_range", self.aisle_range, 1.5, 10.0)
        check_pair("car_distance_range", self.car_distance_range, 5.0, self.x_range[1])
        check_in_range("car_max_bearing", self.car_max_bearing, 0.0, math.pi / 2)
        check_pair("atv_start_range", self.atv_start_range, 0.0, self.x_range[1] - 40.0)
        check_in_range("goal_distance", self.goal_distance, 1.0, self.x_range[1])


def _car_spot_checker(layout: CityLayout, clearance: float):
    """``is_free(p_xy, yaw)`` for a car: on a street, ``clearance`` from every footprint."""
    half = TARGET_KINDS["car"]
    reach = math.hypot(half[0], half[1])
    fp = layout.footprints

    def is_free(p_xy, _yaw):
        if layout.grid.street_at(p_xy, margin=reach + 0.3) is None:
            return False
        if len(fp):
            dx = np.maximum.reduce([fp[:, 0] - p_xy[0], np.zeros(len(fp)), p_xy[0] - fp[:, 1]])
            dy = np.maximum.reduce([fp[:, 2] - p_xy[1], np.zeros(len(fp)), p_xy[1] - fp[:, 3]])
            if np.min(np.hypot(dx, dy)) < reach + clearance:
                return False
        return True

    return is_free


def _car_yaw(layout: CityLayout):
    def yaw_of(rng, p_xy):
        street = layout.grid.street_at(p_xy)
        base = math.pi / 2 if street is not None and street[0] == "x" else 0.0
        # a wreck sits askew, either way round
        return base + rng.uniform(-0.35, 0.35) + (math.pi if rng.random() < 0.5 else 0.0)

    return yaw_of


def make_urban(rng: np.random.Generator, config: UrbanConfig = UrbanConfig(), target_kind: str | None = "car") -> Scene:
    """Generate a city scene (pure data, no PyBullet).

    :param rng: the only source of randomness; same generator state, same scene.
    :param config: city parameters.
    :param target_kind: ``"car"`` (HuntUrban-v0): a stationary wreck on a street 35-70 m
        ahead within +-15 deg of +x; ``"mannequin_atv"`` (HuntPursuit-v0): a mannequin on
        an ATV driving the street grid (:func:`hunt_env.scenes.targets.make_atv_path`)
        from 20-30 m ahead on the flight street, heading +x; ``None``: no target,
        ``meta["goal_distance"]`` set.
    :return: the :class:`Scene`; ``meta`` holds ``name``, ``n_buildings``,
        ``n_containers``, ``corridor`` ``(x0, x1, half_width, max_height)``, ``streets``
        (the :class:`StreetGrid`), ``altitude`` and, without a target, ``goal_distance``.
    """
    if target_kind not in (None, "car", "mannequin_atv"):
        raise ValueError(f"make_urban target_kind must be 'car', 'mannequin_atv' or None, got {target_kind!r}")
    c = config
    corridor = Corridor(c.x_range[0], c.corridor_length, c.corridor_half_width, c.corridor_max_height)
    layout = make_city_blocks(
        rng,
        c.blocks,
        c.x_range,
        (-c.half_width, c.half_width),
        corridor=corridor,
        compound_blocks=c.compound_blocks,
        compound_x_range=c.compound_x_range,
        compound_depth=c.compound_depth,
        aisle_range=c.aisle_range,
    )
    target = None
    if target_kind == "car":
        p_xy, yaw, found = place_ahead(
            rng, c.car_distance_range, c.car_max_bearing, _car_spot_checker(layout, 1.0), _car_yaw(layout)
        )
        if not found:  # the flight street always has room at bearing 0; this is a guard
            raise RuntimeError("no street spot for the car; widen car_max_bearing or car_distance_range")
        target = stationary_target("car", p_xy, yaw)
    elif target_kind == "mannequin_atv":
        x0 = rng.uniform(*c.atv_start_range)
        target = Target("mannequin_atv", make_atv_path(rng, layout.grid, (x0, 0.0), c.atv))
    n_containers = sum(1 for o in layout.obstacles if o.size in (CONTAINER_20FT, CONTAINER_40FT))
    m = c.bounds_margin
    meta = {
        "name": {"car": "urban_search", "mannequin_atv": "urban_pursuit", None: "urban"}[target_kind],
        "n_buildings": len(layout.obstacles) - n_containers,
        "n_containers": n_containers,
        "corridor": (corridor.x0, corridor.x1, corridor.half_width, corridor.max_height),
        "streets": layout.grid,
        "altitude": c.altitude,
    }
    if target_kind is None:
        meta["goal_distance"] = c.goal_distance
    return Scene(
        obstacles=layout.obstacles,
        bounds=(c.x_range[0] - m, c.x_range[1] + m, -c.half_width - m, c.half_width + m),
        start=(0.0, 0.0, c.altitude),
        start_yaw=0.0,
        target=target,
        ceiling=c.ceiling,
        meta=meta,
    )
