"""The package's range checks and the task set-point limits."""

import math

import numpy as np
import pytest

from hunt_env.tasks import SETPOINT_LIMITS, TASKS, check_setpoint, with_overrides
from hunt_env.validation import check_in_range, check_pair


def test_check_in_range_returns_the_converted_value():
    assert check_in_range("x", "2.5", 0.0, 3.0) == 2.5
    assert check_in_range("width", 64.0, 16, 320, int) == 64 and isinstance(
        check_in_range("w", 64.0, 16, 320, int), int
    )
    assert check_in_range("x", np.float32(1.0), 1.0, 1.0) == 1.0  # bounds inclusive


@pytest.mark.parametrize("value", [-0.1, 3.5, math.nan, math.inf, "fast", None, [1.0, 2.0]])
def test_check_in_range_refuses_with_the_name_range_and_value(value):
    with pytest.raises(ValueError) as exc:
        check_in_range("noise_scale", value, 0.0, 3.0)
    assert str(exc.value) == f"noise_scale must be in [0.0, 3.0], got {value!r}"


def test_check_in_range_names_the_unit():
    with pytest.raises(ValueError, match=r"^speed must be in \[0.1, 20.0\] m/s, got -1$"):
        check_in_range("speed", -1, 0.1, 20.0, unit="m/s")
    with pytest.raises(ValueError, match="depth_resolution width"):
        check_in_range("depth_resolution width", math.inf, 16, 320, int)


def test_check_pair():
    check_pair("x_range", (-10.0, 70.0), -100.0, 500.0)
    check_pair("x_range", (5.0, 5.0), 0.0, 10.0)
    for bad in [(70.0, -10.0), (-200.0, 0.0), (1.0, 2.0, 3.0), (1.0,)]:
        with pytest.raises(ValueError, match=r"^x_range must be a pair \(a, b\) with -100.0 <= a <= b <= 500.0, got "):
            check_pair("x_range", bad, -100.0, 500.0)


def test_setpoints_have_one_set_of_limits():
    assert SETPOINT_LIMITS == {
        "altitude": (0.5, 50.0, "m"),
        "speed": (0.1, 20.0, "m/s"),
        "time_limit": (1.0, 3600.0, "s"),
        "hold_time": (0.0, 3600.0, "s"),
    }
    assert check_setpoint("speed", "4") == 4.0
    for name, (lo, hi, unit) in SETPOINT_LIMITS.items():
        assert check_setpoint(name, lo) == lo and check_setpoint(name, hi) == hi
        with pytest.raises(ValueError, match=rf"^{name} must be in \[{lo}, {hi}\] {unit}, got "):
            check_setpoint(name, hi * 2)
        # the same check guards a TaskSpec built by hand
        with pytest.raises(ValueError, match=rf"^{name} must be in \[{lo}, {hi}\] {unit}, got "):
            with_overrides(TASKS["HuntForest-v0"], **{name: lo - 1.0})
