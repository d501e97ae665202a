"""eval.leaderboard on a tiny suite: the three pages, reproducible numbers, resume."""

import json
import os

import pytest

from eval import leaderboard
from eval.io import read_jsonl

TINY = [
    "--envs",
    "HuntForest-v0,HuntTraverse-v0",
    "--policies",
    "hunt,random",
    "--episodes",
    "1",
    "--speeds",
    "2,4",
    "--env-kwargs",
    json.dumps({"time_limit": 2.0, "depth_resolution": [16, 12]}),
    "--workers",
    "2",
    "--no-progress",
    "--no-safety-filter",
]


def _load(out):
    with open(os.path.join(out, "leaderboard.json")) as f:
        return json.load(f)


def test_tiny_leaderboard_writes_all_pages_and_reproduces(tmp_path):
    out = str(tmp_path / "board")
    content = leaderboard.main(TINY + ["--out", out])
    for name in (
        "leaderboard.md",
        "leaderboard.html",
        "leaderboard.json",
        "speed_sweep.png",
        "success_rates.png",
        "config.json",
    ):
        assert os.path.exists(os.path.join(out, name)), name
    # 2 envs x 2 policies on the board; the sweep adds 4 m/s (2 m/s is the board cell itself).
    assert len(content["board"]) == 4
    assert len(read_jsonl(os.path.join(out, "episodes.jsonl"))) == 4 + 4
    sweep = content["speed_sweep"]
    assert set(sweep) == {"HuntTraverse-v0", "HuntForest-v0"}
    assert [q["speed"] for q in sweep["HuntForest-v0"]["hunt"]] == [2.0, 4.0]
    table = {row["mission"]: row for row in content["table_i"]}
    assert table["Forest Search"]["simulation"]["velocity_mean"]["n"] == 1
    assert table["Urban Search"]["simulation"] is None and table["Urban Search"]["paper"]["velocity_mean"] == 8.85
    with open(os.path.join(out, "leaderboard.html")) as f:
        page = f.read()
    assert page.count("data:image/png;base64,") == 2 and "Table I" in page and "<img" in page
    with open(os.path.join(out, "leaderboard.md")) as f:
        md = f.read()
    assert "field (paper Table I)" in md and "simulation (HuntForest-v0, 1 episode)" in md

    # Same seeds, same numbers: a fresh rerun reproduces everything but the timings.
    again = str(tmp_path / "again")
    leaderboard.main(TINY + ["--out", again])
    first, second = _load(out), _load(again)
    assert "policy_ms_mean" not in json.dumps({k: v for k, v in first.items() if k != "timings"})
    first.pop("timings"), second.pop("timings")
    assert first == second

    # --resume reuses every episode.
    leaderboard.main(TINY + ["--out", out, "--resume"])
    assert len(read_jsonl(os.path.join(out, "episodes.jsonl"))) == 8
    resumed = _load(out)
    # The wall time of the run that made the episodes survives the resume.
    runs = resumed.pop("timings")["invocations"]
    assert [r["episodes_run"] for r in runs] == [8, 0]
    assert runs[1]["command"].endswith("--resume") and runs[0]["wall_s"] > runs[1]["wall_s"] > 0
    assert resumed == first
    with open(os.path.join(out, "leaderboard.md")) as f:
        header = f.read().split("\n\n")[1]
    assert f"over 2 invocations: {runs[0]['wall_s']:.0f} s running 8 episodes" in header


def test_discovered_checkpoints_run_where_and_how_they_were_trained():
    """Shipped students are ctbr policies for one task each: the board makes their cells
    with that action type, on that task only (PPO's ``<name>/model.zip`` layout too)."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    entries = {}
    for e in leaderboard.discover_policies(os.path.join(here, "checkpoints")):
        prefix, _, path = e.spec.partition(":")
        entries[f"{prefix}:{os.path.relpath(path, here)}" if path else prefix] = e
    assert entries["hunt"] == leaderboard.Entry("hunt", None, {})
    assert entries["bc:checkpoints/bc_forest_ctbr.zip"].envs == ("HuntForest-v0",)
    assert entries["dagger:checkpoints/dagger_traverse_ctbr.zip"].envs == ("HuntTraverse-v0",)
    ppo = entries["ppo:checkpoints/ppo_forest_ctbr/model.zip"]
    assert ppo.envs == ("HuntForest-v0",) and ppo.env_kwargs == {"action_type": "ctbr"}
    assert len(entries) == 3 + 5


def test_discovery_skips_unknown_and_corrupt_zips(tmp_path, capsys):
    (tmp_path / "notes.zip").write_bytes(b"not a zip")
    (tmp_path / "bc_broken.zip").write_bytes(b"not a zip either")
    entries = leaderboard.discover_policies(str(tmp_path))
    assert [e.spec for e in entries] == ["hunt", "hover", "random"]
    err = capsys.readouterr().err
    assert "notes.zip: no registered loader" in err and "bc_broken.zip" in err and "skipped" in err


def test_policies_flag_carries_the_checkpoint_action_type():
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    spec = "bc:" + os.path.join(here, "checkpoints", "bc_traverse_ctbr.zip")
    assert leaderboard.entry_for(spec).env_kwargs == {"action_type": "ctbr"}
    assert leaderboard.entry_for("hover") == leaderboard.Entry("hover")


def test_student_cells_run_with_their_action_type(tmp_path):
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    spec = "dagger:" + os.path.join(here, "checkpoints", "dagger_traverse_ctbr.zip")
    out = str(tmp_path / "board")
    content = leaderboard.main(
        [
            "--envs",
            "HuntTraverse-v0",
            "--policies",
            spec,
            "--episodes",
            "1",
            "--speeds",
            "2",
            "--env-kwargs",
            json.dumps({"time_limit": 1.0}),
            "--workers",
            "1",
            "--no-progress",
            "--no-safety-filter",
            "--out",
            out,
        ]
    )
    (cell,) = content["board"]
    assert cell["env_kwargs"] == {"action_type": "ctbr", "time_limit": 1.0}
    (record,) = read_jsonl(os.path.join(out, "episodes.jsonl"))
    assert record.get("error") is None, record.get("error")
    assert record["status"] == "ok" and record["metrics"]["steps"] == 50
    assert record["metrics"]["distance_m"] > 0.3  # it flies (1 s from hover)


def test_figure_labels_name_checkpoints_by_file():
    from eval.plots import short_label

    assert short_label("bc:checkpoints/bc_forest_ctbr.zip + filter") == "bc_forest_ctbr + filter"
    assert short_label("ppo:checkpoints/ppo_forest_ctbr/model.zip") == "ppo_forest_ctbr"
    assert short_label("ppo:runs/forest.zip") == "ppo:forest"
    assert short_label("hunt + filter") == "hunt + filter"
    assert short_label("mypkg.pilots:Pilot") == "mypkg.pilots:Pilot"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--episode-timeout", "0"], "--episode-timeout must be > 0 s, got 0.0"),
        (["--workers", "-1"], "--workers must be >= 0, got -1"),
        (["--backend", "slurm"], "--backend must be one of ('process', 'ray'), got 'slurm'"),
        (["--suite", "huge"], "--suite must be one of ('short', 'standard'), got 'huge'"),
    ],
)
def test_bad_arguments_name_themselves(argv, message, capsys):
    """The rollout options eval.run and eval.leaderboard share are checked in one place."""
    with pytest.raises(SystemExit) as exc:
        leaderboard.main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err
