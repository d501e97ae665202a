"""Loiter/track hysteresis on tr(P)."""

import math

import numpy as np
import pytest

from controllers.hunt.switching import TAU_DOWN_DEFAULT, TAU_UP_DEFAULT, Mode, ModeSwitch, ModeSwitchConfig


def test_thresholds_validate_and_name_the_values():
    with pytest.raises(ValueError, match=r"tau_up=8\.0, tau_down=1\.5"):
        ModeSwitch(8.0, 1.5)
    with pytest.raises(ValueError, match=r"tau_up=2\.0, tau_down=2\.0"):
        ModeSwitch(2.0, 2.0)
    with pytest.raises(ValueError, match="tau_up"):
        ModeSwitch(-1.0, 2.0)
    with pytest.raises(ValueError, match="tau_down"):
        ModeSwitchConfig(1.0, math.inf)
    assert (ModeSwitch().tau_up, ModeSwitch().tau_down) == (TAU_UP_DEFAULT, TAU_DOWN_DEFAULT) == (1.5, 8.0)


def test_switching_sequence_with_hysteresis():
    sw = ModeSwitch(1.5, 8.0)
    assert sw.mode is Mode.LOITER
    steps = [
        (math.inf, Mode.LOITER, False),
        (5.0, Mode.LOITER, False),
        (1.5, Mode.TRACK, True),  # <= tau_up
        (3.0, Mode.TRACK, False),
        (7.99, Mode.TRACK, False),  # inside the band: hold
        (8.0, Mode.LOITER, True),  # >= tau_down
        (2.0, Mode.LOITER, False),  # inside the band: hold
        (0.4, Mode.TRACK, True),
        (float("nan"), Mode.LOITER, True),  # no information counts as lost
    ]
    for trace, mode, switched in steps:
        assert sw.update(trace) is switched
        assert sw.mode is mode and sw.switched is switched
    assert sw.switch_count == 4
    sw.reset()
    assert sw.mode is Mode.LOITER and sw.switch_count == 0 and not sw.switched


def test_no_chattering_for_a_noisy_trace_around_a_threshold():
    rng = np.random.default_rng(0)
    # Around tau_up: a single-threshold rule chatters, the hysteresis switches once.
    trace = TAU_UP_DEFAULT + rng.normal(0.0, 0.3, 2000)
    naive = int(np.sum(np.diff((trace <= TAU_UP_DEFAULT).astype(int)) != 0))
    sw = ModeSwitch()
    switches = sum(sw.update(t) for t in trace)
    assert naive > 500
    assert switches == 1 and sw.mode is Mode.TRACK
    # Around tau_down while tracking: one switch back, then it stays in loiter.
    sw = ModeSwitch(initial=Mode.TRACK)
    trace = TAU_DOWN_DEFAULT + rng.normal(0.0, 1.0, 2000)
    assert sum(sw.update(t) for t in trace) == 1 and sw.mode is Mode.LOITER
    # Noise spanning the whole band switches only on excursions past both thresholds.
    sw = ModeSwitch()
    trace = 4.75 + rng.normal(0.0, 1.5, 2000)
    naive_mid = int(np.sum(np.diff((trace <= 4.75).astype(int)) != 0))
    switches = sum(sw.update(t) for t in trace)
    assert naive_mid > 800
    assert 0 < switches < 0.1 * naive_mid
