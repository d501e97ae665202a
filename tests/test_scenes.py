"""Scene generators: determinism, densities, placement constraints, the ATV's dynamics,
the flight corridors, the bounded set of obstacle shapes, config validation."""

from __future__ import annotations

import math
from collections import Counter
from functools import cache

import numpy as np
import pytest

from hunt_env.scenes.base import TARGET_KINDS, Obstacle, Scene
from hunt_env.scenes.canopy import CanopyConfig, canopy_size_catalogue, make_canopy
from hunt_env.scenes.city import CONTAINER_20FT, CONTAINER_40FT, CityBlockConfig, box_footprint, urban_size_catalogue
from hunt_env.scenes.forest import (
    FOREST_SEARCH,
    FOREST_TRAVERSE,
    POISSON_PACKING,
    TRUNK_RADIUS_LIMITS,
    UNDERGROWTH_RADIUS,
    ForestConfig,
    forest_size_catalogue,
    make_forest,
    poisson_radius,
)
from hunt_env.scenes.targets import AtvPathConfig
from hunt_env.scenes.urban import UrbanConfig, make_urban

GENERATORS = {
    "forest": lambda rng: make_forest(rng, FOREST_SEARCH, target_kind="mannequin"),
    "traverse": lambda rng: make_forest(rng, FOREST_TRAVERSE, target_kind=None),
    "urban": lambda rng: make_urban(rng, UrbanConfig(), target_kind="car"),
    "pursuit": lambda rng: make_urban(rng, UrbanConfig(), target_kind="mannequin_atv"),
    "canopy": lambda rng: make_canopy(rng, CanopyConfig()),
}


@cache
def scene(name: str, seed: int) -> Scene:
    return GENERATORS[name](np.random.default_rng(seed))


def signature(s: Scene):
    """Everything that defines a scene, in comparable form."""
    target = None
    if s.target is not None:
        p = s.target.path
        target = (s.target.kind, p.times.tobytes(), p.positions.tobytes(), p.yaws.tobytes())
    return (s.obstacles, s.bounds, s.start, s.start_yaw, s.ceiling, target)


def test_obstacle_top_is_its_highest_point():
    assert Obstacle("cylinder", (1.0, 2.0, 6.0), (0.2, 12.0)).top == 12.0  # centre at half height
    assert Obstacle("box", (0.0, 0.0, 4.5), (6.0, 4.0, 4.5)).top == 9.0
    assert Obstacle("sphere", (3.0, 0.0, 8.0), (2.5,)).top == 10.5


def footprint(ob):
    if ob.kind == "box":
        return box_footprint(ob)
    r = ob.size[0]
    return (ob.position[0] - r, ob.position[0] + r, ob.position[1] - r, ob.position[1] + r)


def trunks(s: Scene):
    c = [o for o in s.obstacles if o.kind == "cylinder"]
    xy = np.array([o.position[:2] for o in c]).reshape(-1, 2)
    rh = np.array([o.size for o in c]).reshape(-1, 2)
    return xy, rh


def rect_distance(p_xy: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Distance from each point (N, 2) to the nearest rectangle (M, 4) [m]."""
    dx = np.maximum(np.maximum(fp[None, :, 0] - p_xy[:, None, 0], p_xy[:, None, 0] - fp[None, :, 1]), 0.0)
    dy = np.maximum(np.maximum(fp[None, :, 2] - p_xy[:, None, 1], p_xy[:, None, 1] - fp[None, :, 3]), 0.0)
    return np.hypot(dx, dy).min(axis=1)


# ----------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_same_seed_same_scene_different_seed_different(name):
    a = GENERATORS[name](np.random.default_rng(7))
    b = GENERATORS[name](np.random.default_rng(7))
    c = GENERATORS[name](np.random.default_rng(8))
    assert signature(a) == signature(b)
    assert a.obstacles != c.obstacles
    assert len(a.obstacles) > 20


@pytest.mark.parametrize("name", sorted(GENERATORS))
def test_start_bounds_and_meta(name):
    s = scene(name, 0)
    assert s.start_yaw == 0.0 and s.start[:2] == (0.0, 0.0)
    assert s.start[2] == (2.0 if name in ("forest", "traverse") else 12.0)
    x0, x1, y0, y1 = s.bounds
    assert x0 < 0.0 < x1 and y0 < 0.0 < y1
    for ob in s.obstacles:
        fx0, fx1, fy0, fy1 = footprint(ob)
        assert x0 <= fx0 and fx1 <= x1 and y0 <= fy0 and fy1 <= y1
    assert s.ceiling > s.start[2]
    assert "name" in s.meta
    if s.target is None:
        assert s.meta["goal_distance"] > 0 and s.meta["goal_distance"] < x1
    if name in ("forest", "traverse", "canopy"):
        assert s.meta["density"] > 0


# ----------------------------------------------------------------------------- forest


@pytest.mark.parametrize("config", [FOREST_SEARCH, FOREST_TRAVERSE], ids=["search", "traverse"])
def test_forest_density_matches_keyword(config):
    measured = []
    for seed in range(3):
        s = make_forest(np.random.default_rng(seed), config)
        xy, _ = trunks(s)
        area = (config.x_range[1] - config.x_range[0]) * 2 * config.half_width
        area -= math.pi * (config.clear_radius + 0.2) ** 2
        measured.append(len(xy) / area)
        # the sample really is a Poisson disk of the documented radius
        d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
        np.fill_diagonal(d, np.inf)
        assert d.min() >= poisson_radius(config.density) - 1e-9
        assert len(xy) < 400  # trunk budget for render time
    ratio = np.mean(measured) / config.density
    assert abs(ratio - 1.0) < 0.15, ratio
    # the documented relation density * r^2 = POISSON_PACKING holds to 3 %
    packing = np.mean(measured) * poisson_radius(config.density) ** 2
    assert abs(packing / POISSON_PACKING - 1.0) < 0.03, packing


def test_forest_trunks_sizes_and_takeoff_zone():
    for seed in range(3):
        for name in ("forest", "traverse"):
            s = scene(name, seed)
            xy, rh = trunks(s)
            lo, hi = TRUNK_RADIUS_LIMITS
            assert rh[:, 0].min() >= lo - 1e-12 and rh[:, 0].max() <= hi + 1e-12
            assert np.allclose(rh[:, 0] / 0.05, np.round(rh[:, 0] / 0.05))
            assert rh[:, 1].min() >= 12.0 and rh[:, 1].max() <= 20.0
            # trunks stand on the ground, above the ceiling
            assert np.allclose([o.position[2] for o in s.obstacles if o.kind == "cylinder"], rh[:, 1] / 2)
            assert rh[:, 1].min() > s.ceiling
            # take-off zone: no trunk surface or bush within clear_radius of the start
            assert (np.hypot(xy[:, 0], xy[:, 1]) - rh[:, 0]).min() >= FOREST_SEARCH.clear_radius
            bushes = np.array([o.position for o in s.obstacles if o.kind == "sphere"])
            assert len(bushes) > 0.05 * len(xy)
            assert (np.hypot(bushes[:, 0], bushes[:, 1]) - UNDERGROWTH_RADIUS).min() >= FOREST_SEARCH.clear_radius
            assert bushes[:, 2].min() >= 0.5 and bushes[:, 2].max() <= 1.5
            # trunks never overlap (Poisson radius > twice the largest radius)
            d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
            np.fill_diagonal(d, np.inf)
            assert d.min() > 2 * hi


def test_forest_mannequin_placement():
    for seed in range(20):
        s = scene("forest", seed)
        assert s.target is not None and s.target.kind == "mannequin"
        p = s.target.path.position(0.0)
        d, bearing = math.hypot(p[0], p[1]), math.atan2(p[1], p[0])
        assert 25.0 <= d <= 40.0
        assert abs(bearing) <= math.radians(25.0) + 1e-12
        assert p[2] == pytest.approx(TARGET_KINDS["mannequin"][2])
        xy, rh = trunks(s)
        assert (np.hypot(*(xy - p[:2]).T) - rh[:, 0]).min() >= 1.5
        bushes = np.array([o.position[:2] for o in s.obstacles if o.kind == "sphere"])
        assert (np.hypot(*(bushes - p[:2]).T) - UNDERGROWTH_RADIUS).min() >= 1.5
        assert np.all(s.target.path.velocity(3.0) == 0.0)


def test_forest_rejects_other_targets():
    with pytest.raises(ValueError, match="target_kind"):
        make_forest(np.random.default_rng(0), FOREST_SEARCH, target_kind="car")


# ----------------------------------------------------------------------------- urban


def test_urban_buildings_containers_and_corridor():
    tall_off_corridor = 0
    for seed in range(10):
        s = scene("urban", seed)
        cx0, cx1, hw, hmax = s.meta["corridor"]
        assert (cx0, cx1, hw, hmax) == (-20.0, 100.0, 8.0, 9.0)
        n_containers = 0
        for ob in s.obstacles:
            assert ob.kind == "box"
            fx0, fx1, fy0, fy1 = footprint(ob)
            meets = fx1 >= cx0 and fx0 <= cx1 and fy1 >= -hw and fy0 <= hw
            if meets:
                assert ob.top <= hmax + 1e-9
            elif ob.top > 12.0:
                tall_off_corridor += 1
            if ob.size in (CONTAINER_20FT, CONTAINER_40FT):
                n_containers += 1
                level = (ob.position[2] - ob.size[2]) / (2 * ob.size[2])
                assert abs(level - round(level)) < 1e-9 and 0 <= round(level) <= 2
            else:
                assert 4.0 <= ob.size[0] <= 10.0 and 4.0 <= ob.size[1] <= 10.0
                assert 6.0 <= 2 * ob.size[2] <= 30.0
                assert np.allclose(np.asarray(ob.size) / 0.5, np.round(np.asarray(ob.size) / 0.5))
                assert ob.position[2] == ob.size[2]
        assert n_containers >= 8
        assert s.meta["n_containers"] == n_containers
        # the flight line itself (12 m, the first 100 m) is open sky above every roof
        line = np.stack([np.linspace(0, 100, 201), np.zeros(201)], axis=1)
        fp = np.array([box_footprint(o) for o in s.obstacles if o.top > 9.0 + 1e-9])
        assert rect_distance(line, fp).min() >= hw
    assert tall_off_corridor >= 10  # the city stays realistic off the corridor


def test_urban_car_on_street_ahead():
    half = TARGET_KINDS["car"]
    reach = math.hypot(half[0], half[1])
    for seed in range(20):
        s = scene("urban", seed)
        assert s.target.kind == "car"
        p = s.target.path.position(0.0)
        d, bearing = math.hypot(p[0], p[1]), math.atan2(p[1], p[0])
        assert 35.0 <= d <= 70.0
        assert abs(bearing) <= math.radians(15.0) + 1e-12
        assert p[2] == pytest.approx(half[2])
        assert s.meta["streets"].street_at(p[:2], margin=reach) is not None
        fp = np.array([box_footprint(o) for o in s.obstacles])
        assert rect_distance(p[None, :2], fp)[0] >= reach + 1.0


def test_atv_path_dynamics_and_streets():
    cfg = AtvPathConfig()
    half = TARGET_KINDS["mannequin_atv"]
    vmax = amax = 0.0
    vmin = clear = math.inf
    for seed in range(20):
        s = scene("pursuit", seed)
        path = s.target.path
        assert s.target.kind == "mannequin_atv"
        assert len(path.times) == 2401 and path.times[-1] == pytest.approx(120.0)
        dt = path.times[1] - path.times[0]
        assert dt == pytest.approx(0.05)
        p = path.positions
        assert np.allclose(p[:, 2], half[2])
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt
        a = np.linalg.norm(p[2:] - 2 * p[1:-1] + p[:-2], axis=1) / dt**2
        # parked for start_delay, then pulls away from rest within the acceleration bound
        parked = int(round(cfg.start_delay / dt))
        assert cfg.start_delay == 5.0 and np.all(v[:parked] == 0.0) and 0.0 < v[parked] < 1.0
        assert np.all(path.velocity(2.0) == 0.0) and path.yaw(2.0) == pytest.approx(path.yaws[0])
        assert v[parked + int(5.0 / dt)] > 2.5  # moving 5 s later
        vmax, amax = max(vmax, v.max()), max(amax, a.max())
        vmin = min(vmin, v[parked + int(round(2.0 / dt)) :].min())  # 2 s after pulling away
        assert v.max() - v.min() > 4.0  # the speed profile varies
        # starts 20-30 m ahead on the flight street, heading roughly +x
        assert 20.0 <= p[0, 0] <= 30.0 and abs(p[0, 1]) <= cfg.max_offset + 1e-9
        assert abs(path.yaws[0]) < 0.3
        x0, x1, y0, y1 = s.bounds
        assert p[:, 0].min() > x0 and p[:, 0].max() < x1 and p[:, 1].min() > y0 and p[:, 1].max() < y1
        # on the street grid: clear of every building and container
        fp = np.array([box_footprint(o) for o in s.obstacles])
        clear = min(clear, rect_distance(p[::4, :2], fp).min())
        grid = s.meta["streets"]
        assert all(grid.street_at(q) is not None for q in p[::20, :2])
    assert vmax <= 10.0 + 1e-9
    assert amax <= 3.0
    assert vmin >= 1.9
    assert clear >= math.hypot(half[0], half[1]) + 1.0


# ----------------------------------------------------------------------------- canopy


def test_canopy_corridor_and_layout():
    for seed in range(5):
        s = scene("canopy", seed)
        cx0, cx1, hw, hmax = s.meta["corridor"]
        assert (hw, hmax) == (5.0, 9.5)
        n_crowns = n_boxes = 0
        for ob in s.obstacles:
            fx0, fx1, fy0, fy1 = footprint(ob)
            if fy1 >= -hw and fy0 <= hw:
                assert ob.top <= hmax + 1e-9
            if ob.kind == "sphere":
                n_crowns += 1
                assert 1.5 <= ob.size[0] <= 3.0 and ob.position[0] + ob.size[0] <= 80.0
                assert ob.position[2] - ob.size[0] >= 1.0
            if ob.kind == "box":
                n_boxes += 1
                assert fx0 >= 80.0 and fx1 <= 200.0
        assert n_crowns == s.meta["n_trees"] == sum(o.kind == "cylinder" for o in s.obstacles)
        assert 100 <= n_crowns <= 250 and n_boxes >= 10
        assert s.meta["goal_distance"] == 150.0
        # level flight at 12 m along y = 0 clears everything by >= 2.5 m vertically
        assert max(o.top for o in s.obstacles if footprint(o)[2] <= 0.0 <= footprint(o)[3]) <= 9.5 + 1e-9


# ----------------------------------------------------------------------------- pooling


def keys(s: Scene) -> set:
    return {(o.kind, tuple(o.size)) for o in s.obstacles}


def test_distinct_shapes_bounded_over_200_seeds():
    # small forests (the size samplers are those of the full ones) keep this fast
    small_forest = ForestConfig(
        x_range=(-5.0, 25.0), half_width=10.0, target_distance_range=(10.0, 20.0), goal_distance=20.0
    )
    small_canopy = CanopyConfig(
        forest_x_range=(-5.0, 25.0), forest_half_width=8.0, city_length=60.0, goal_distance=50.0
    )
    seen = {"forest": set(), "urban": set(), "canopy": set()}
    pool, pool_at_20, largest = Counter(), 0, 0  # bodies a pooling world holds for the forests
    for seed in range(200):
        rng = np.random.default_rng(seed)
        forest = make_forest(rng, small_forest)
        seen["forest"] |= keys(forest)
        for key, count in Counter((o.kind, tuple(o.size)) for o in forest.obstacles).items():
            pool[key] = max(pool[key], count)
        largest = max(largest, len(forest.obstacles))
        pool_at_20 = sum(pool.values()) if seed == 19 else pool_at_20
        seen["urban"] |= keys(make_urban(rng, UrbanConfig(), target_kind=None))
        seen["canopy"] |= keys(make_canopy(rng, small_canopy))
    catalogues = {
        "forest": forest_size_catalogue(small_forest) | forest_size_catalogue(FOREST_TRAVERSE),
        "urban": urban_size_catalogue(),
        "canopy": canopy_size_catalogue(small_canopy),
    }
    for name in seen:
        assert seen[name] <= catalogues[name], seen[name] - catalogues[name]
        assert len(catalogues[name]) < 300
    # full-size scenes stay in the same catalogues
    for seed in range(3):
        assert keys(scene("forest", seed)) | keys(scene("traverse", seed)) <= catalogues["forest"]
        assert keys(scene("pursuit", seed)) <= catalogues["urban"]
        assert keys(scene("canopy", seed)) <= canopy_size_catalogue()
    # stratified sizes: the forest pool saturates near the largest scene
    assert sum(pool.values()) <= 1.2 * largest
    assert sum(pool.values()) - pool_at_20 <= 0.1 * sum(pool.values())
    union = seen["forest"] | seen["urban"] | seen["canopy"]
    assert len(union) < 300
    assert (len(seen["forest"]), len(seen["urban"])) > (40, 60)  # the catalogues are really used


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "factory, field, value",
    [
        (ForestConfig, "density", 0.5),
        (ForestConfig, "density", 0.0),
        (ForestConfig, "trunk_radius_median", 0.6),
        (ForestConfig, "trunk_height_range", (20.0, 12.0)),
        (ForestConfig, "undergrowth", 1.5),
        (ForestConfig, "clear_radius", -1.0),
        (ForestConfig, "ceiling", 30.0),
        (ForestConfig, "target_max_bearing", 2.0),
        (ForestConfig, "goal_distance", 500.0),
        (UrbanConfig, "corridor_max_height", 20.0),
        (UrbanConfig, "car_max_bearing", 2.0),
        (UrbanConfig, "compound_blocks", 9),
        (UrbanConfig, "x_range", (10.0, 50.0)),
        (CityBlockConfig, "footprint_sizes", (5.0,)),
        (CityBlockConfig, "street_width_range", (15.0, 10.0)),
        (CityBlockConfig, "tall_fraction", 1.5),
        (CanopyConfig, "crown_radius_range", (3.0, 1.5)),
        (CanopyConfig, "density", 1.0),
        (CanopyConfig, "corridor_max_height", 5.0),
        (CanopyConfig, "goal_distance", 1000.0),
        (AtvPathConfig, "speed_range", (10.0, 2.0)),
        (AtvPathConfig, "max_accel", 0.1),
        (AtvPathConfig, "max_offset", 5.5),
    ],
)
def test_bad_config_names_the_field(factory, field, value):
    with pytest.raises(ValueError, match=field):
        factory(**{field: value})


def test_density_too_high_for_the_area_is_refused():
    with pytest.raises(ValueError, match="density"):
        ForestConfig(density=0.2, x_range=(-10.0, 200.0), half_width=30.0)


# ----------------------------------------------------------------------------- preview


def test_preview_draws_a_scene(tmp_path):
    pytest.importorskip("matplotlib")
    from hunt_env.scenes.preview import draw_scene

    out = tmp_path / "pursuit.png"
    draw_scene(scene("pursuit", 0), out=str(out))
    assert out.stat().st_size > 10_000


def test_every_forest_is_full():
    """No seed gives a degenerate (early-terminated) Poisson-disk forest."""
    from hunt_env.scenes.forest import sample_tree_positions

    for spacing in (3.5, 2.75):
        density = 1.0 / spacing**2
        counts = [
            len(sample_tree_positions(np.random.default_rng(s), density, (-10, 70), (-17, 17))) for s in range(60)
        ]
        assert min(counts) >= 0.8 * density * 80 * 34, (spacing, min(counts))


@pytest.mark.parametrize("density", [1.0 / 3.5**2, 1.0 / 2.75**2, 0.02])
def test_poisson_disk_fill_is_scipys_fill_space(density):
    """The forest's Bridson sampler draws scipy's points bit for bit, from the same stream."""
    from scipy.stats import qmc

    from hunt_env.scenes.forest import POISSON_CANDIDATES, poisson_disk_fill

    def engine(rng):
        return qmc.PoissonDisk(
            2,
            radius=poisson_radius(density),
            hypersphere="volume",
            ncandidates=POISSON_CANDIDATES,
            rng=rng,
            l_bounds=[-10.0, -17.0],
            u_bounds=[70.0, 17.0],
        )

    for seed in range(4):
        r1, r2 = np.random.default_rng(seed), np.random.default_rng(seed)
        ours, theirs = poisson_disk_fill(engine(r1)), engine(r2).fill_space()
        assert ours.dtype == theirs.dtype == np.float64
        assert ours.shape == theirs.shape and len(ours) > 0.8 * density * 80 * 34
        assert ours.tobytes() == theirs.tobytes()
        assert r1.integers(2**62) == r2.integers(2**62)  # the caller's generator goes on alike
    with pytest.raises(ValueError, match="unused 2-D"):
        poisson_disk_fill(qmc.PoissonDisk(2, radius=0.1, hypersphere="surface"))
