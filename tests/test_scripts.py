"""The hunt_env scripts' command lines: ``hunt_env.bench``, ``hunt_env.record`` and
``hunt_env.scenes.preview`` (the flags that README.md and docs/ use)."""

import numpy as np
import pytest

from hunt_env import bench, record
from hunt_env.actions import hover_action
from hunt_env.cli import parse_args
from hunt_env.env import HuntEnv
from hunt_env.scenes import preview


def test_bench_flags():
    args = parse_args(bench.Args, ["--seconds", "20", "--resets", "1000", "--json"])
    assert (args.env, args.seconds, args.resets, args.json) == ((), 20.0, 1000, True)
    args = parse_args(bench.Args, ["--env", "HuntForest-v0,HuntUrban-v0"])
    assert (args.env, args.seconds, args.resets, args.json) == (("HuntForest-v0", "HuntUrban-v0"), 10.0, 100, False)
    assert args.realism == ("ideal",)
    assert parse_args(bench.Args, ["--realism", "ideal,field"]).realism == ("ideal", "field")
    assert args.ctrl_freq == (50.0,) and parse_args(bench.Args, ["--ctrl-freq", "50,10"]).ctrl_freq == (50.0, 10.0)


def test_bench_times_a_lower_control_rate_with_its_camera():
    """At 10 Hz the camera runs at 10 Hz (30 Hz cannot exceed the control rate): 0.5 s of
    flight is 5 steps, and the real-time factor is flight seconds per wall second."""
    row = bench.measure("HuntTraverse-v0", True, 0.5, 1, ctrl_freq=10.0)
    assert (row["ctrl_freq"], row["steps"]) == (10.0, 5)
    assert row["real_time_factor"] == pytest.approx(row["steps_per_s"] / 10.0)


def test_bench_times_field_realism_beside_ideal():
    ideal = bench.measure("HuntForest-v0", False, 0.5, 2)
    field = bench.measure("HuntForest-v0", False, 0.5, 2, realism="field")
    assert (ideal["realism"], field["realism"]) == ("ideal", "field") and field["steps"] == ideal["steps"] == 25
    assert field["steps_per_s"] > 0


@pytest.mark.parametrize(
    "argv",
    [["--env", "HuntMars-v0"], ["--seconds", "0"], ["--resets", "-1"], ["--realism", "windy"], ["--ctrl-freq", "5"]],
)
def test_bench_bad_flags_are_usage_errors(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        parse_args(bench.Args, argv)
    assert exc.value.code == 2 and argv[0] in capsys.readouterr().err


def test_record_flags_and_default_actor():
    args = parse_args(record.Args, ["--env", "HuntUrban-v0", "--policy", "controllers.cascade:CascadeController"])
    assert (args.env, args.seed, args.out, args.seconds) == ("HuntUrban-v0", 0, "episode.gif", None)
    assert args.policy == "controllers.cascade:CascadeController"
    with pytest.raises(SystemExit) as exc:
        parse_args(record.Args, ["--out", "episode.png"])
    assert exc.value.code == 2
    env = HuntEnv("HuntForest-v0", action_type="ctbr", depth=False)
    try:
        act = record.load_actor(None, env)
        np.testing.assert_array_equal(act({}), hover_action("ctbr", env.vehicle))
        assert act({})[0] == pytest.approx(-0.5) and not np.any(act({})[1:])
    finally:
        env.close()


def test_preview_command_writes_the_image(tmp_path, capsys):
    args = parse_args(preview.Args, ["--scene", "urban", "--seed", "1"])
    assert (args.scene, args.seed, args.out) == ("urban", 1, "scene.png")
    with pytest.raises(SystemExit) as exc:
        parse_args(preview.Args, ["--scene", "mars"])
    assert exc.value.code == 2
    out = tmp_path / "urban.png"
    preview.main(["--scene", "urban", "--seed", "1", "--out", str(out)])
    assert out.stat().st_size > 10_000 and f"wrote {out}" in capsys.readouterr().out


def test_list_flags_keep_a_json_item_whole():
    """A comma inside an item's braces does not split it (policy specs such as
    ``hunt:{"nmpc": {...}}`` in ``--policies``)."""
    from eval.leaderboard import Args

    spec = 'hunt:{"nmpc": {"tilt_limit": 0.8, "cbf_rate": 5.0}}'
    args = parse_args(Args, ["--policies", f"{spec},hover", "--envs", "HuntForest-v0,HuntUrban-v0"])
    assert args.policies == (spec, "hover")
    assert args.envs == ("HuntForest-v0", "HuntUrban-v0")


def test_controllers_bench_rates_flag_and_closed_loop():
    from controllers import bench as cbench

    assert parse_args(cbench.Args, []).rates == ("50:30", "200:60")
    assert cbench.parse_rates("200:60") == (200.0, 60.0)
    for bad in ("200", "60:200", "fast:30"):
        with pytest.raises(ValueError, match="--rates"):
            cbench.parse_rates(bad)
    with pytest.raises(SystemExit) as exc:
        parse_args(cbench.Args, ["--rates", "50:30,30:50"])
    assert exc.value.code == 2
    loop = cbench.closed_loop(ctrl_freq=200.0, depth_rate=60.0, seconds=0.1)
    assert loop["steps"] == 20 and loop["ctrl_freq"] == 200.0 and loop["depth_rate"] == 60.0
    assert loop["real_time_factor"] > 0 and 0 < loop["expert_share"] < 1


def test_every_entry_point_prints_its_help(capsys):
    """``--help`` of each command renders (a ``%`` in a field's docstring is escaped)."""
    import importlib

    helps = {}
    for name in ("train.student", "train.distill", "train.ppo", "train.figures", "eval.leaderboard", "eval.run"):
        module = importlib.import_module(name)
        with pytest.raises(SystemExit) as stop:
            parse_args(module.Args, ["--help"], prog=f"python -m {name}")
        assert stop.value.code == 0
        helps[name] = " ".join(capsys.readouterr().out.split())
        assert f"python -m {name}" in helps[name]
    assert "down to 5 % of it" in helps["train.student"]
