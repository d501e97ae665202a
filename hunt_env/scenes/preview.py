"""Top-down picture of a generated scene (a quick visual check of the generators).

::

    python -m hunt_env.scenes.preview --scene forest --seed 0 --out scene.png

Scenes: ``forest`` (HuntForest-v0), ``traverse`` (HuntTraverse-v0), ``urban``
(HuntUrban-v0), ``pursuit`` (HuntPursuit-v0), ``canopy`` (HuntCanopy-v0). Obstacles are
drawn as footprints coloured by their top height, the target's path as a line (start
marked), the take-off point and the flight direction (+x) as an arrow, the episode bounds,
the low-airspace corridor and the goal distance where the scene has them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hunt_env.cli import parse_args
from hunt_env.scenes.base import Scene
from hunt_env.validation import check_choice

__all__ = ["SCENES", "make_scene", "draw_scene", "main", "Args"]


def _forest(rng):
    from hunt_env.scenes.forest import FOREST_SEARCH, make_forest

    return make_forest(rng, FOREST_SEARCH, target_kind="mannequin")


def _traverse(rng):
    from hunt_env.scenes.forest import FOREST_TRAVERSE, make_forest

    return make_forest(rng, FOREST_TRAVERSE, target_kind=None)


def _urban(rng):
    from hunt_env.scenes.urban import UrbanConfig, make_urban

    return make_urban(rng, UrbanConfig(), target_kind="car")


def _pursuit(rng):
    from hunt_env.scenes.urban import UrbanConfig, make_urban

    return make_urban(rng, UrbanConfig(), target_kind="mannequin_atv")


def _canopy(rng):
    from hunt_env.scenes.canopy import CanopyConfig, make_canopy

    return make_canopy(rng, CanopyConfig())


#: Scene name -> generator taking a ``numpy.random.Generator``.
SCENES = {"forest": _forest, "traverse": _traverse, "urban": _urban, "pursuit": _pursuit, "canopy": _canopy}


def make_scene(name: str, seed: int) -> Scene:
    """The default scene ``name`` for ``seed``."""
    check_choice("scene", name, tuple(SCENES))
    return SCENES[name](np.random.default_rng(seed))


def _rectangle_corners(x: float, y: float, hx: float, hy: float, yaw: float) -> list[tuple[float, float]]:
    """Corners of a ``2 hx`` x ``2 hy`` rectangle centred on ``(x, y)``, rotated by ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return [(x + c * u - s * v, y + s * u + c * v) for u, v in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]


def _draw_obstacles(ax, fig, scene: Scene) -> None:
    """Footprints coloured by top height: trunks and boxes solid, crowns translucent."""
    import matplotlib
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle, Polygon

    tops = np.array([o.top for o in scene.obstacles]) if scene.obstacles else np.zeros(0)
    norm = matplotlib.colors.Normalize(vmin=0.0, vmax=max(1.0, float(tops.max()) if len(tops) else 1.0))
    cmap = plt.get_cmap("viridis")

    solid, solid_top, crowns, crown_top = [], [], [], []
    for ob, top in zip(scene.obstacles, tops):
        x, y = ob.position[0], ob.position[1]
        if ob.kind == "cylinder":
            solid.append(Circle((x, y), ob.size[0]))
            solid_top.append(top)
        elif ob.kind == "sphere":
            crowns.append(Circle((x, y), ob.size[0]))
            crown_top.append(top)
        else:
            solid.append(Polygon(_rectangle_corners(x, y, ob.size[0], ob.size[1], ob.yaw), closed=True))
            solid_top.append(top)
    if crowns:
        pc = PatchCollection(crowns, cmap=cmap, norm=norm, alpha=0.35, edgecolor="darkgreen", linewidth=0.3)
        pc.set_array(np.array(crown_top))
        ax.add_collection(pc)
    if solid:
        pc = PatchCollection(solid, cmap=cmap, norm=norm, edgecolor="k", linewidth=0.3)
        pc.set_array(np.array(solid_top))
        ax.add_collection(pc)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=ax, label="obstacle top [m]", fraction=0.03, pad=0.01)


def _draw_layout(ax, scene: Scene) -> None:
    """Episode bounds, the low-airspace corridor, the goal line, take-off and heading."""
    from matplotlib.patches import Rectangle

    x0, x1, y0, y1 = scene.bounds
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, edgecolor="red", linestyle="--", label="bounds"))
    corridor = scene.meta.get("corridor")
    if corridor is not None:
        cx0, cx1, hw, hmax = corridor
        ax.add_patch(
            Rectangle((cx0, -hw), cx1 - cx0, 2 * hw, color="orange", alpha=0.15, label=f"corridor (tops <= {hmax:g} m)")
        )
    goal = scene.meta.get("goal_distance")
    if goal is not None:
        ax.axvline(goal, color="magenta", linestyle=":", label=f"goal x = {goal:g} m")

    sx, sy = scene.start[0], scene.start[1]
    ax.plot(sx, sy, marker="^", color="blue", markersize=10, label=f"start (z = {scene.start[2]:g} m)")
    length = 0.08 * (x1 - x0)
    ax.annotate(
        "",
        xy=(sx + length * math.cos(scene.start_yaw), sy + length * math.sin(scene.start_yaw)),
        xytext=(sx, sy),
        arrowprops=dict(arrowstyle="->", color="blue", linewidth=2),
    )


def _draw_target(ax, scene: Scene) -> None:
    """The target's path, its box at the start and a ring marking the start."""
    from matplotlib.patches import Polygon

    if scene.target is None:
        return
    path = scene.target.path
    p = path.positions
    if len(p) > 1:
        ax.plot(p[:, 0], p[:, 1], color="red", linewidth=1.2, label=f"{scene.target.kind} path")
    hx, hy, _ = scene.target.half_extents
    ax.add_patch(Polygon(_rectangle_corners(p[0, 0], p[0, 1], hx, hy, float(path.yaws[0])), closed=True, color="red"))
    ax.plot(
        p[0, 0],
        p[0, 1],
        marker="o",
        markersize=9,
        markerfacecolor="none",
        color="red",
        label=f"{scene.target.kind} start",
    )


def draw_scene(scene: Scene, out: str | None = None, title: str | None = None):
    """Draw ``scene`` top-down; save to ``out`` when given. Returns the figure."""
    import matplotlib

    if out is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0, x1, y0, y1 = scene.bounds
    aspect = (y1 - y0) / (x1 - x0)
    fig, ax = plt.subplots(figsize=(12, max(3.0, 12 * aspect) + 1.0))
    _draw_obstacles(ax, fig, scene)
    _draw_layout(ax, scene)
    _draw_target(ax, scene)
    ax.set_xlim(x0 - 2, x1 + 2)
    ax.set_ylim(y0 - 2, y1 + 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    name = scene.meta.get("name", "scene")
    ax.set_title(title or f"{name}: {len(scene.obstacles)} obstacles")
    ax.legend(loc="upper left", fontsize=8, framealpha=0.8)
    fig.tight_layout()
    if out is not None:
        fig.savefig(out, dpi=110)
        plt.close(fig)
    return fig


@dataclass
class Args:
    scene: str = "forest"
    """scene to draw: forest, traverse, urban, pursuit or canopy"""
    seed: int = 0
    """scene seed"""
    out: str = "scene.png"
    """output image path"""

    def __post_init__(self):
        check_choice("--scene", self.scene, tuple(SCENES))


def main(argv=None) -> None:
    args = parse_args(Args, argv, description=__doc__, prog="python -m hunt_env.scenes.preview")
    scene = make_scene(args.scene, args.seed)
    draw_scene(scene, out=args.out, title=f"{args.scene}, seed {args.seed}: {len(scene.obstacles)} obstacles")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
