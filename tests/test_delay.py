"""Delay compensation: the commands in flight over the published latency and delay."""

import numpy as np
import pytest

from controllers.hunt.delay import DelayPredictor, delay_segments
from controllers.hunt.model import discrete_dynamics, hover_state
from hunt_env.vehicle import VehicleParams


def test_segments_cover_the_latency_and_the_delay_oldest_command_first():
    assert delay_segments(0.0, 0.0, 0.02) == []
    # Estimate 5 ms old, command delay 20 ms, 50 Hz: the command of two steps ago flies
    # the first 5 ms, the previous one the next 20 ms.
    segs = delay_segments(0.005, 0.020, 0.02)
    assert [j for j, _ in segs] == [2, 1]
    assert [h for _, h in segs] == pytest.approx([0.005, 0.020])
    assert delay_segments(0.0, 0.010, 0.02) == [(1, pytest.approx(0.010))]
    rng = np.random.default_rng(0)
    for lead, delay, dt in rng.uniform([0, 0, 0.002], [0.1, 0.1, 0.05], (50, 3)):
        segs = delay_segments(lead, delay, dt)
        assert sum(h for _, h in segs) == pytest.approx(lead + delay)
        assert all(0 < h <= dt + 1e-12 for _, h in segs)
        assert [j for j, _ in segs] == sorted((j for j, _ in segs), reverse=True)
    with pytest.raises(ValueError, match="command_delay_s"):
        delay_segments(0.0, -0.01, 0.02)


def test_predictor_rolls_the_state_through_the_commands_sent():
    veh = VehicleParams()
    idle = DelayPredictor(veh, 0.02, 0.0, 0.0)
    x0 = hover_state((1.0, 2.0, 3.0), yaw=0.3)
    assert not idle.active and idle.predict(x0) is x0

    pred = DelayPredictor(veh, 0.02, 0.005, 0.02)
    assert pred.active
    # Before any command the motors hold the hover: a hovering state stays put.
    np.testing.assert_allclose(pred.predict(x0), x0, atol=1e-9)
    f = discrete_dynamics(veh, None)
    x0[3:6] = [2.0, -0.5, 0.3]
    u_old, u_new = np.full(4, veh.hover_thrust * 1.3), np.array([2.0, 3.0, 2.5, 3.5])
    pred.sent(u_old)
    pred.sent(u_new)
    expected = np.asarray(f(np.asarray(f(x0, u_old, 0.005)).ravel(), u_new, 0.02)).ravel()
    expected[6:10] /= np.linalg.norm(expected[6:10])
    got = pred.predict(x0)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    # 25 ms at 2 m/s forward moves the prediction 5 cm forward (plus the climb's share).
    assert got[0] - x0[0] == pytest.approx(0.05, abs=2e-3)
    pred.reset()
    np.testing.assert_allclose(pred.predict(hover_state()), hover_state(), atol=1e-9)
