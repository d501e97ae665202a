"""Seeded city blocks: a street grid, buildings on lots and container compounds.

The city generator of HuntUrban-v0, HuntPursuit-v0 (:mod:`hunt_env.scenes.urban`) and the
city half of HuntCanopy-v0 (:mod:`hunt_env.scenes.canopy`).

Layout.  Streets (10-15 m wide) form a grid with jittered block sizes (30-60 m); one
east-west street is always centred on ``y = 0``.  Each block is split into 1-4 lots per
axis (about 14 m each); a lot holds one building (a box, footprint 8-20 m, jittered inside
the lot) or stays open ground.  A block may be a container compound instead: rows of ISO
shipping containers (6.06 x 2.44 x 2.59 m and 12.19 x 2.44 x 2.59 m) end to end, aisles
between rows, stacks 1-3 high.  Within a :class:`Corridor` nothing rises above its
``max_height``.

Size quantisation (the world pools one collision shape per distinct ``(kind, size)``):
building footprints come from a catalogue of side lengths (8, 12, 16, 20 m), heights are
whole storeys (3 m: 6, 9, ..., 30 m), so every half extent is a multiple of 0.5 m and a
city uses at most 4 x 4 x 9 = 144 building shapes; containers use the two ISO sizes
exactly, each level of a stack a separate box (:func:`urban_size_catalogue`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hunt_env.scenes.base import Obstacle
from hunt_env.scenes.forest import LENGTH_STEP, quantise
from hunt_env.scenes.targets import StreetGrid
from hunt_env.validation import check_in_range, check_pair

__all__ = [
    "CONTAINER_20FT",
    "CONTAINER_40FT",
    "Corridor",
    "CityBlockConfig",
    "CityLayout",
    "box_footprint",
    "make_street_grid",
    "make_city_blocks",
    "urban_size_catalogue",
]

#: ISO container half extents [m] (length, width, height): 20 ft and 40 ft.
CONTAINER_20FT = (3.03, 1.22, 1.295)
CONTAINER_40FT = (6.095, 1.22, 1.295)


@dataclass(frozen=True)
class Corridor:
    """An axis-aligned column of airspace kept low: ``x0 <= x <= x1``, ``|y| <= half_width``.

    Every obstacle whose footprint meets it has its top at or below ``max_height`` [m].
    """

    x0: float
    x1: float
    half_width: float
    max_height: float

    def meets(self, x_min: float, x_max: float, y_min: float, y_max: float) -> bool:
        """Whether the footprint rectangle overlaps the corridor."""
        return x_max >= self.x0 and x_min <= self.x1 and y_max >= -self.half_width and y_min <= self.half_width


@dataclass(frozen=True)
class CityBlockConfig:
    """Street grid and buildings (shared by HuntUrban/HuntPursuit and HuntCanopy).

    Lengths in metres.
    """

    #: Block side lengths between streets [m].
    block_size_range: tuple[float, float] = (30.0, 60.0)
    #: Street widths [m].
    street_width_range: tuple[float, float] = (10.0, 15.0)
    #: Catalogue of building footprint side lengths [m] (each a multiple of 1 m, 8-20 m).
    footprint_sizes: tuple[float, ...] = (8.0, 12.0, 16.0, 20.0)
    #: Storey height [m]; building heights are whole storeys (a multiple of 1 m).
    storey_height: float = 3.0
    #: Building heights [m].
    height_range: tuple[float, float] = (6.0, 30.0)
    #: Probability that a building is taller than 12 m (the loiter altitude).
    tall_fraction: float = 0.35
    #: Probability that a lot stays open ground (parking, yards).
    empty_lot_fraction: float = 0.1
    #: Least distance from a building to its block's edge (the kerb) [m].
    setback: float = 1.0
    #: Nominal lot side [m]: a block splits into floor(side / lot_size) lots per axis (1-4).
    lot_size: float = 14.0

    def __post_init__(self):
        check_pair("block_size_range", self.block_size_range, 10.0, 200.0)
        check_pair("street_width_range", self.street_width_range, 6.0, 40.0)
        if not self.footprint_sizes or any(
            not (8.0 <= f <= 20.0) or abs(f - round(f)) > 1e-9 for f in self.footprint_sizes
        ):
            raise ValueError(f"footprint_sizes must be whole metres in [8, 20], got {self.footprint_sizes!r}")
        if tuple(sorted(self.footprint_sizes)) != tuple(self.footprint_sizes):
            raise ValueError(f"footprint_sizes must be increasing, got {self.footprint_sizes!r}")
        if not (1.0 <= self.storey_height <= 6.0) or abs(self.storey_height - round(self.storey_height)) > 1e-9:
            raise ValueError(f"storey_height must be whole metres in [1, 6], got {self.storey_height!r}")
        check_pair("height_range", self.height_range, self.storey_height, 100.0)
        check_in_range("tall_fraction", self.tall_fraction, 0.0, 1.0)
        check_in_range("empty_lot_fraction", self.empty_lot_fraction, 0.0, 1.0)
        check_in_range("setback", self.setback, 0.0, 5.0)
        check_in_range("lot_size", self.lot_size, self.footprint_sizes[0] + 2 * self.setback, 100.0)
        if self.footprint_sizes[0] + 2 * self.setback > self.block_size_range[0]:
            raise ValueError(
                f"setback {self.setback!r} m leaves no room for a {self.footprint_sizes[0]} m building "
                f"in a {self.block_size_range[0]} m block"
            )

    def storeys(self) -> np.ndarray:
        """The possible building heights [m]."""
        lo = math.ceil(self.height_range[0] / self.storey_height - 1e-9)
        hi = math.floor(self.height_range[1] / self.storey_height + 1e-9)
        return np.arange(lo, hi + 1) * self.storey_height


@dataclass(frozen=True)
class CityLayout:
    """What :func:`make_city_blocks` returns (plain data).

    :param obstacles: buildings and containers.
    :param grid: the street network.
    :param blocks: block rectangles ``(x_min, x_max, y_min, y_max)`` [m].
    :param compound_blocks: indices into ``blocks`` holding container compounds.
    :param footprints: ``(N, 4)`` axis-aligned footprints of ``obstacles`` [m].
    """

    obstacles: tuple[Obstacle, ...]
    grid: StreetGrid
    blocks: tuple[tuple[float, float, float, float], ...]
    compound_blocks: tuple[int, ...]
    footprints: np.ndarray


def box_footprint(ob: Obstacle) -> tuple[float, float, float, float]:
    """Axis-aligned footprint ``(x_min, x_max, y_min, y_max)`` of a box obstacle [m]."""
    c, s = abs(math.cos(ob.yaw)), abs(math.sin(ob.yaw))
    hx = c * ob.size[0] + s * ob.size[1]
    hy = s * ob.size[0] + c * ob.size[1]
    x, y = ob.position[0], ob.position[1]
    return (x - hx, x + hx, y - hy, y + hy)


def _street_axis(rng, lo: float, hi: float, anchor: float, cfg: CityBlockConfig):
    """Street centres and widths along one axis: one at ``anchor``, then blocks both ways
    while the street stays inside ``[lo, hi]``."""
    w0 = rng.uniform(*cfg.street_width_range)
    streets = [(anchor, w0)]
    for sign in (1.0, -1.0):
        c, w = anchor, w0
        while True:
            block = rng.uniform(*cfg.block_size_range)
            w2 = rng.uniform(*cfg.street_width_range)
            # the last block shrinks to fit the range, down to the smallest block size
            room = (hi - (c + w / 2) if sign > 0 else (c - w / 2) - lo) - w2
            if room < cfg.block_size_range[0]:
                break
            block = min(block, room)
            c2 = c + sign * (w / 2 + block + w2 / 2)
            streets.append((c2, w2))
            c, w = c2, w2
    streets.sort()
    return tuple(float(s[0]) for s in streets), tuple(float(s[1]) for s in streets)


def make_street_grid(rng: np.random.Generator, cfg: CityBlockConfig, x_range, y_range, y_anchor: float = 0.0):
    """A street grid filling ``x_range`` x ``y_range`` [m].

    The first north-south street's west kerb is at ``x_range[0]``; an east-west street is
    centred on ``y_anchor``.

    :return: ``(grid, blocks)``: the :class:`StreetGrid` and the block rectangles (between
        streets, plus edge blocks between the outermost streets and the range).
    """
    w = rng.uniform(*cfg.street_width_range)
    xs, wx = _street_axis(rng, x_range[0], x_range[1], x_range[0] + w / 2, cfg)
    ys, wy = _street_axis(rng, y_range[0], y_range[1], y_anchor, cfg)
    grid = StreetGrid(xs, wx, ys, wy)

    def spans(lo, hi, centres, widths):
        out = [(centres[k] + widths[k] / 2, centres[k + 1] - widths[k + 1] / 2) for k in range(len(centres) - 1)]
        # edge blocks between the outermost streets and the range, where one fits
        lo_edge, hi_edge = (lo, centres[0] - widths[0] / 2), (centres[-1] + widths[-1] / 2, hi)
        if lo_edge[1] - lo_edge[0] >= cfg.block_size_range[0]:
            out.insert(0, (lo_edge[1] - min(lo_edge[1] - lo_edge[0], cfg.block_size_range[1]), lo_edge[1]))
        if hi_edge[1] - hi_edge[0] >= cfg.block_size_range[0]:
            out.append((hi_edge[0], hi_edge[0] + min(hi_edge[1] - hi_edge[0], cfg.block_size_range[1])))
        return out

    blocks = [
        (bx0, bx1, by0, by1)
        for bx0, bx1 in spans(x_range[0], x_range[1], xs, wx)
        for by0, by1 in spans(y_range[0], y_range[1], ys, wy)
    ]
    return grid, tuple(blocks)


def _building_height(rng, cfg: CityBlockConfig) -> float:
    storeys = cfg.storeys()
    tall = storeys[storeys > 12.0]
    low = storeys[storeys <= 12.0]
    pool = tall if (len(tall) and (rng.random() < cfg.tall_fraction or not len(low))) else low
    return float(rng.choice(pool))


def _fill_block_with_buildings(rng, cfg: CityBlockConfig, block, corridor: Corridor | None) -> list[Obstacle]:
    x0, x1, y0, y1 = block
    sizes = np.asarray(cfg.footprint_sizes)
    lots = []
    splits = []
    for lo, hi in ((x0, x1), (y0, y1)):
        span = hi - lo
        n = int(min(4, max(1, span // cfg.lot_size)))
        edges = lo + span * np.arange(n + 1) / n
        splits.append(list(zip(edges[:-1], edges[1:])))
    for lx in splits[0]:
        for ly in splits[1]:
            lots.append((lx, ly))
    out = []
    for (ax, bx), (ay, by) in lots:
        if rng.random() < cfg.empty_lot_fraction:
            continue
        fit_x = sizes[sizes <= bx - ax - 2 * cfg.setback]
        fit_y = sizes[sizes <= by - ay - 2 * cfg.setback]
        if not len(fit_x) or not len(fit_y):
            continue
        # mostly the largest footprint that fits: a built-up city, not a suburb
        sx = float(fit_x[-1] if rng.random() < 0.6 else rng.choice(fit_x))
        sy = float(fit_y[-1] if rng.random() < 0.6 else rng.choice(fit_y))
        cx = rng.uniform(ax + cfg.setback + sx / 2, bx - cfg.setback - sx / 2)
        cy = rng.uniform(ay + cfg.setback + sy / 2, by - cfg.setback - sy / 2)
        h = _building_height(rng, cfg)
        if corridor is not None and corridor.meets(cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2):
            allowed = cfg.storeys()[cfg.storeys() <= corridor.max_height + 1e-9]
            if not len(allowed):
                continue  # no building is low enough: open ground
            h = min(h, float(allowed[-1]))
        half = quantise((sx / 2, sy / 2, h / 2), LENGTH_STEP)
        out.append(Obstacle("box", (float(cx), float(cy), float(half[2])), tuple(float(v) for v in half)))
    return out


def _fill_block_with_containers(rng, block, aisle_range, corridor: Corridor | None) -> list[Obstacle]:
    """Rows of containers along the block's long side; aisles between rows."""
    x0, x1, y0, y1 = block
    margin = 1.5
    along_x = (x1 - x0) >= (y1 - y0)
    # work in a frame whose u axis runs along the rows
    u0, u1, w0, w1 = (x0, x1, y0, y1) if along_x else (y0, y1, x0, x1)
    u0, u1, w0, w1 = u0 + margin, u1 - margin, w0 + margin, w1 - margin
    width = 2 * CONTAINER_20FT[1]
    level = 2 * CONTAINER_20FT[2]
    aisle = rng.uniform(*aisle_range)
    n_rows = int((w1 - w0 + aisle) // (width + aisle))
    spare = (w1 - w0) - (n_rows * width + (n_rows - 1) * aisle)
    out = []
    for r in range(n_rows):
        w = w0 + spare / 2 + width / 2 + r * (width + aisle)
        u = u0
        while True:
            if rng.random() < 0.12:
                u += 6.5  # a missing container: an empty slot in the row
            half = CONTAINER_40FT if rng.random() < 0.5 else CONTAINER_20FT
            if u + 2 * half[0] > u1:
                half = CONTAINER_20FT
                if u + 2 * half[0] > u1:
                    break
            cu = u + half[0]
            u += 2 * half[0] + rng.uniform(0.3, 1.0)
            stack = int(rng.choice([1, 2, 3], p=[0.45, 0.35, 0.20]))
            cx, cy = (cu, w) if along_x else (w, cu)
            hx, hy = (half[0], half[1]) if along_x else (half[1], half[0])
            if corridor is not None and corridor.meets(cx - hx, cx + hx, cy - hy, cy + hy):
                stack = min(stack, int(corridor.max_height // level))
            yaw = 0.0 if along_x else math.pi / 2
            for k in range(stack):
                out.append(Obstacle("box", (float(cx), float(cy), half[2] + k * level), half, yaw))
    return out


def make_city_blocks(
    rng: np.random.Generator,
    cfg: CityBlockConfig,
    x_range,
    y_range,
    corridor: Corridor | None = None,
    compound_blocks: int = 0,
    compound_x_range=(-math.inf, math.inf),
    compound_depth: float = 30.0,
    aisle_range=(3.0, 5.0),
) -> CityLayout:
    """City blocks filling ``x_range`` x ``y_range`` [m] (an east-west street on y = 0).

    :param corridor: airspace kept below its ``max_height``.
    :param compound_blocks: how many blocks become container compounds, chosen among the
        blocks that touch the ``y = 0`` street with their centre x in ``compound_x_range``
        (fewer if fewer qualify).
    :param compound_depth: a compound fills its block up to this far from the street [m].
    :param aisle_range: width of the aisles between container rows [m].
    """
    grid, blocks = make_street_grid(rng, cfg, x_range, y_range, 0.0)
    j0 = grid.street_y.index(0.0)
    kerb_s = grid.street_y[j0] - grid.width_y[j0] / 2
    kerb_n = grid.street_y[j0] + grid.width_y[j0] / 2
    candidates = [
        k
        for k, (bx0, bx1, by0, by1) in enumerate(blocks)
        if compound_x_range[0] <= 0.5 * (bx0 + bx1) <= compound_x_range[1]
        and (abs(by1 - kerb_s) < 1e-9 or abs(by0 - kerb_n) < 1e-9)
    ]
    n = min(compound_blocks, len(candidates))
    compounds = tuple(sorted(int(k) for k in rng.choice(candidates, size=n, replace=False))) if n else ()
    obstacles: list[Obstacle] = []
    for k, block in enumerate(blocks):
        if k in compounds:
            # the compound fronts the flight street, at most compound_depth deep
            bx0, bx1, by0, by1 = block
            if by0 >= kerb_n - 1e-9:
                block = (bx0, bx1, by0, min(by1, by0 + compound_depth))
            else:
                block = (bx0, bx1, max(by0, by1 - compound_depth), by1)
            obstacles += _fill_block_with_containers(rng, block, aisle_range, corridor)
        else:
            obstacles += _fill_block_with_buildings(rng, cfg, block, corridor)
    footprints = np.array([box_footprint(o) for o in obstacles], dtype=float).reshape(-1, 4)
    return CityLayout(tuple(obstacles), grid, blocks, compounds, footprints)


def urban_size_catalogue(cfg: CityBlockConfig = CityBlockConfig(), containers: bool = True) -> frozenset:
    """Every ``(kind, size)`` key the city generators can emit with ``cfg``."""
    halves = [float(v) for v in quantise(np.asarray(cfg.footprint_sizes) / 2, LENGTH_STEP)]
    heights = [float(v) for v in quantise(cfg.storeys() / 2, LENGTH_STEP)]
    keys = {("box", (hx, hy, hz)) for hx in halves for hy in halves for hz in heights}
    if containers:
        keys |= {("box", CONTAINER_20FT), ("box", CONTAINER_40FT)}
    return frozenset(keys)
