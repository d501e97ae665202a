"""The package's range checks and the task set-point limits."""

import math

import numpy as np
import pytest

from hunt_env.tasks import SETPOINT_LIMITS, TASKS, check_setpoint, with_overrides
from hunt_env.validation import check_at_least, check_choice, check_in_range, check_pair, check_positive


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


def test_check_positive_returns_the_value():
    assert check_positive("--seconds", 2.5) == 2.5
    assert check_positive("dt", np.float64(1e-9), finite=True) == 1e-9
    assert check_positive("ttc_max", math.inf) == math.inf  # infinite passes unless finite


@pytest.mark.parametrize("value", [0, -1.0, math.nan])
def test_check_positive_refuses_with_todays_message(value):
    with pytest.raises(ValueError) as exc:
        check_positive("--seconds", value)
    assert str(exc.value) == f"--seconds must be > 0, got {value!r}"


def test_check_positive_names_the_unit_and_refuses_infinity_when_finite():
    with pytest.raises(ValueError, match=r"^--episode-timeout must be > 0 s, got 0$"):
        check_positive("--episode-timeout", 0, unit="s")
    with pytest.raises(ValueError, match=r"^discrete_dynamics: dt must be > 0 \[s\], got inf$"):
        check_positive("discrete_dynamics: dt", math.inf, unit="[s]", finite=True)


def test_check_at_least():
    assert check_at_least("--n", 1, 1) == 1
    assert check_at_least("--resets", 0, 0) == 0
    assert check_at_least("beta", math.inf, 0) == math.inf
    for value, lo in [(0, 1), (-1, 0), (math.nan, 0)]:
        with pytest.raises(ValueError) as exc:
            check_at_least("--workers", value, lo)
        assert str(exc.value) == f"--workers must be >= {lo}, got {value!r}"
    with pytest.raises(ValueError, match=r"^margin must be >= 0, got inf$"):
        check_at_least("margin", math.inf, 0, finite=True)


def test_check_choice():
    assert check_choice("--backend", "ray", ("local", "ray")) == "ray"
    for value in ["Ray", None, ["local"]]:
        with pytest.raises(ValueError) as exc:
            check_choice("--backend", value, ("local", "ray"))
        assert str(exc.value) == f"--backend must be one of ('local', 'ray'), got {value!r}"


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
