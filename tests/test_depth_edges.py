"""The compiled depth-edge pass equals the numpy reference bit for bit: the same image and
the generator left in the same state, on frames the field environments render and on
images built to hit ties, borders, missing returns and the far plane."""

import numpy as np
import pytest

import hunt_env.env as env_module
from hunt_env.actions import hover_action
from hunt_env.env import HuntEnv
from hunt_env.sensors.depth_edges import _edge_artefacts_numpy, edge_artefacts

FRAMES_PER_ENV = 100


def _generator(state: dict) -> np.random.Generator:
    rng = np.random.default_rng()
    rng.bit_generator.state = state
    return rng


def _assert_same(depth, clean, far, rate, state, jump=None):
    """Run both on generators in ``state``: equal images, equal states afterwards."""
    kw = {} if jump is None else {"jump": jump}
    rng_kernel, rng_numpy = _generator(state), _generator(state)
    out_kernel = edge_artefacts(depth, clean, far, rate, rng_kernel, **kw)
    out_numpy = _edge_artefacts_numpy(depth, clean, far, rate, rng_numpy, **kw)
    assert out_kernel.dtype == out_numpy.dtype == np.float32
    assert np.array_equal(out_kernel, out_numpy)
    assert rng_kernel.bit_generator.state == rng_numpy.bit_generator.state
    return out_kernel


def _captured_frames(env_id: str, seed: int) -> list[tuple]:
    """``FRAMES_PER_ENV`` calls of the field environment's edge pass: (reading, clean, far,
    rate, generator state before the call), flying on the hover action with a jitter."""
    calls = []

    def record(depth, clean, far, rate, rng, *args):
        calls.append((depth.copy(), clean.copy(), far, rate, rng.bit_generator.state))
        return edge_artefacts(depth, clean, far, rate, rng, *args)

    monkey = pytest.MonkeyPatch()
    monkey.setattr(env_module, "edge_artefacts", record)
    env = HuntEnv(env_id, realism="field")
    try:
        hover = hover_action(env.action_type, env.vehicle)
        jitter = np.random.default_rng(seed)
        env.reset(seed=seed)
        while len(calls) < FRAMES_PER_ENV:
            action = np.clip(hover + jitter.normal(0.0, 0.05, hover.shape), -1.0, 1.0).astype(np.float32)
            _, _, term, trunc, _ = env.step(action)
            if term or trunc:
                env.reset()
    finally:
        env.close()
        monkey.undo()
    return calls


@pytest.mark.parametrize("env_id, seed", [("HuntForest-v0", 3), ("HuntUrban-v0", 5), ("HuntCanopy-v0", 7)])
def test_kernel_equals_numpy_on_field_frames(env_id, seed):
    frames = _captured_frames(env_id, seed)
    assert len(frames) >= FRAMES_PER_ENV
    changed = 0
    for depth, clean, far, rate, state in frames:
        assert clean.shape == (48, 64) and rate > 0
        out = _assert_same(depth, clean, far, rate, state)
        changed += int(np.count_nonzero(out != depth))
    assert changed > 0  # the scenes have edges: the comparison covered artefacts


def _synthetic() -> list[np.ndarray]:
    """Clean images that stress the rules: equal steps up and down and left and right (the
    tie-break), edges on every border, missing returns next to returns, pixels at the far
    plane and just below it, ramps, and random blocks."""
    images = []
    a = np.full((12, 16), 4.0)
    a[5, :] = 2.0  # a one-pixel line: its up and down steps tie
    a[:, 7] = 2.0  # and left and right; at (5, 7) all four tie
    images.append(a)
    b = np.full((10, 10), 3.0)
    b[0, :], b[-1, :], b[:, 0], b[:, -1] = 1.0, 8.0, 0.0, 20.0  # every border an edge
    images.append(b)
    c = np.full((9, 11), 6.0)
    c[::2, ::3] = 0.0  # holes: no return next to returns
    c[4, 4:] = 20.0  # the far plane itself
    c[6, :5] = np.nextafter(20.0, 0.0)  # just below it
    images.append(c)
    d = np.tile(np.linspace(2.0, 14.0, 16), (12, 1))  # a ramp (no edges) with a step in it
    d[:, 9:] += 3.0
    d[3, 3] = 0.0
    images.append(d)
    e = np.zeros((6, 7))  # nothing returns at all
    images.append(e)
    f = np.full((1, 5), 2.0)  # too thin for a vertical step
    f[0, 2] = 9.0
    images.append(f)
    # A step that equals 3x its opposite step, and a jump of exactly 10 % of the near side.
    g = np.full((7, 7), 10.0)
    g[3, 3], g[3, 2], g[3, 4] = 13.0, 12.0, 12.0
    g[1, 1] = 11.0
    images.append(g)
    # Equal vertical and horizontal jumps to different sides: the order up, down, left,
    # right picks the side (here 4 m between 6 m above or below and 2 m left or right).
    t = np.full((12, 12), 4.0)
    t[1, 2], t[2, 1] = 6.0, 2.0  # up and left
    t[6, 2], t[5, 3] = 6.0, 2.0  # down and right
    t[2, 8], t[1, 9] = 2.0, 6.0  # up and right
    t[9, 8], t[8, 7] = 2.0, 6.0  # down and left
    images.append(t)
    rng = np.random.default_rng(11)
    for _ in range(40):
        h, w = rng.integers(1, 30, size=2)
        blocks = rng.choice([0.0, 1.0, 2.0, 2.0, 5.0, 19.5, 20.0], size=(h, w))
        noise = rng.choice([0.0, 0.01, 0.3], size=(h, w))
        images.append(np.where(blocks > 0, blocks + noise, 0.0))
    return images


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("rate", [1.0, 0.5, 0.05])
def test_kernel_equals_numpy_on_synthetic_images(dtype, rate):
    for k, clean in enumerate(_synthetic()):
        clean = clean.astype(dtype)
        reading = np.where(clean > 0, clean + 0.02, 0.0)  # float64: the copy rounds it
        for far in (20.0, 19.9, 20.1):  # 19.9 and 20.1 are not float32 numbers
            state = np.random.default_rng([k, int(far * 10)]).bit_generator.state
            _assert_same(reading, clean, far, rate, state)
            _assert_same(reading, clean, far, rate, state, jump=0.3)


def test_kernel_on_a_strided_view():
    """A view (every other column) reads as its copy does."""
    clean = _synthetic()[2].repeat(2, axis=1)[:, ::2]
    assert not clean.flags.c_contiguous
    state = np.random.default_rng(1).bit_generator.state
    _assert_same(clean.astype(np.float32), clean, 20.0, 1.0, state)


def test_zero_rate_returns_the_reading_and_draws_nothing():
    clean = _synthetic()[0]
    reading = clean.astype(np.float32)
    rng = np.random.default_rng(2)
    state = rng.bit_generator.state
    assert edge_artefacts(reading, clean, 20.0, 0.0, rng) is reading
    assert rng.bit_generator.state == state
