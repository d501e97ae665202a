import numpy as np

from hunt_env.clearance import Clearance
from hunt_env.scenes.base import Obstacle, Scene


def _brute(scene, p):
    best = np.inf
    for o in scene.obstacles:
        c = np.asarray(o.position)
        if o.kind == "cylinder":
            r, h = o.size
            radial = np.hypot(*(p - c)[:2]) - r
            axial = abs(p[2] - c[2]) - h / 2
            d = np.hypot(max(radial, 0), max(axial, 0)) + min(max(radial, axial), 0)
        elif o.kind == "sphere":
            d = np.linalg.norm(p - c) - o.size[0]
        else:
            cs, sn = np.cos(o.yaw), np.sin(o.yaw)
            dp = p - c
            local = np.array([cs * dp[0] + sn * dp[1], -sn * dp[0] + cs * dp[1], dp[2]])
            q = np.abs(local) - np.asarray(o.size)
            d = np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0)
        best = min(best, d)
    return best


def test_clearance_matches_brute_force_on_mixed_scene():
    rng = np.random.default_rng(0)
    obs = [
        Obstacle("cylinder", (x, y, 6.0), (r, 12.0))
        for x, y, r in zip(rng.uniform(-20, 20, 60), rng.uniform(-20, 20, 60), rng.choice([0.1, 0.25, 0.4], 60))
    ]
    obs += [Obstacle("box", (5.0, -3.0, 2.0), (2.0, 1.0, 2.0), yaw=0.6), Obstacle("sphere", (-4.0, 6.0, 1.0), (0.5,))]
    scene = Scene(tuple(obs), (-30, 30, -30, 30), (0, 0, 2))
    cl = Clearance(scene)
    for p in rng.uniform([-22, -22, 0.5], [22, 22, 14.0], (300, 3)):
        assert abs(cl.nearest(p) - _brute(scene, p)) < 1e-9
    # a point 1 m in front of the box face (box x half extent 2 along its yawed axis)
    face = np.array([5.0, -3.0, 2.0]) + 3.0 * np.array([np.cos(0.6), np.sin(0.6), 0.0])
    assert abs(Clearance(Scene((obs[-2],), (-30, 30, -30, 30), (0, 0, 2))).nearest(face) - 1.0) < 1e-9
