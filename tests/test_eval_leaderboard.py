"""eval.leaderboard on a tiny suite: the three pages, reproducible numbers, resume."""

import dataclasses
import json
import os

import pytest

import hunt_env
from eval import board_page, leaderboard
from eval.io import read_jsonl
from eval.provenance import file_digest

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
    # 2 envs x 2 policies on the board; the sweep adds 4 m/s for the expert (2 m/s is the
    # board cell itself; random actions do not depend on the speed).
    assert len(content["board"]) == 4
    assert len(read_jsonl(os.path.join(out, "episodes.jsonl"))) == 4 + 2
    assert set(content["speed_sweep"]["HuntForest-v0"]) == {"hunt"}
    sweep = content["speed_sweep"]
    assert set(sweep) == {"HuntTraverse-v0", "HuntForest-v0"}
    assert [q["speed"] for q in sweep["HuntForest-v0"]["hunt"]] == [2.0, 4.0]
    table = {row["mission"]: row for row in content["table_i"]}
    assert table["Forest Search"]["simulation"]["flight_velocity_mean"]["n"] == 1
    assert (
        table["Urban Search"]["simulation"] is None and table["Urban Search"]["paper"]["flight_velocity_mean"] == 8.85
    )
    with open(os.path.join(out, "leaderboard.html")) as f:
        page = f.read()
    # The success bars, the sweep and the sweep against the speed flown.
    assert page.count("data:image/png;base64,") == 3 and "Table I" in page and "<img" in page
    assert "The speed flown" in page and os.path.exists(os.path.join(out, "flown_speed.png"))
    assert all(q["flown_mean"] > 0.0 and q["at_speed"] is not None for q in sweep["HuntForest-v0"]["hunt"])
    with open(os.path.join(out, "leaderboard.md")) as f:
        md = f.read()
    assert "field (paper Table I)" in md and "simulation (HuntForest-v0, 1 episode)" in md
    assert "### Overall over Forest, Traverse (2 tasks)" in md and md.count("### Overall over") == 1

    # Same seeds, same numbers: a fresh rerun reproduces everything but the timings.
    again = str(tmp_path / "again")
    leaderboard.main(TINY + ["--out", again])
    first, second = _load(out), _load(again)
    assert "policy_ms_mean" not in json.dumps({k: v for k, v in first.items() if k != "timings"})
    first.pop("timings"), second.pop("timings")
    assert first == second

    # --resume reuses every episode.
    leaderboard.main(TINY + ["--out", out, "--resume"])
    assert len(read_jsonl(os.path.join(out, "episodes.jsonl"))) == 6
    resumed = _load(out)
    # The wall time of the run that made the episodes survives the resume.
    runs = resumed.pop("timings")["invocations"]
    assert [r["episodes_run"] for r in runs] == [6, 0]
    assert runs[1]["command"].endswith("--resume") and runs[0]["wall_s"] > runs[1]["wall_s"] > 0
    assert resumed == first
    with open(os.path.join(out, "leaderboard.md")) as f:
        header = f.read().split("\n\n")[1]
    assert f"over 2 invocations: {runs[0]['wall_s']:.0f} s running 6 episodes" in header


def test_discovered_checkpoints_run_where_and_how_they_were_trained():
    """Each shipped checkpoint's cells are made on the tasks it was trained on (its own
    metadata) with the interface it was trained with: action type and rates (the 10 Hz
    PPO run flies at 10 Hz); the multi-task students run on every task."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    entries = {}
    for e in leaderboard.discover_policies(os.path.join(here, "checkpoints")):
        prefix, _, path = e.spec.partition(":")
        entries[f"{prefix}:{os.path.relpath(path, here)}" if path else prefix] = e
    assert entries["hunt"] == leaderboard.Entry("hunt", None, {})
    single = {
        "bc:checkpoints/bc_traverse_ctbr/model.zip": ("HuntTraverse-v0", {"action_type": "ctbr"}),
        "ppo:checkpoints/ppo_ft_forest_ctbr/model.zip": ("HuntForest-v0", {"action_type": "ctbr"}),
        "dagger:checkpoints/dagger_forest_speed_ctbr/model.zip": ("HuntForest-v0", {"action_type": "ctbr"}),
        "ppo:checkpoints/ppo_traverse_ctbr_long/model.zip": (
            "HuntTraverse-v0",
            {"action_type": "ctbr", "ctrl_freq": 10, "depth_rate": 10},
        ),
    }
    for spec, (env_id, kwargs) in single.items():
        assert (entries[spec].envs, entries[spec].env_kwargs) == ((env_id,), kwargs), spec
    for name, action_type in (("dagger_all_velocity", "velocity"), ("dagger_all_ctbr", "ctbr")):
        multi = entries[f"dagger:checkpoints/{name}/model.zip"]
        assert set(multi.envs) == set(hunt_env.ENV_IDS) and multi.env_kwargs == {"action_type": action_type}, name
    assert len(entries) == 3 + 6


def test_discovery_skips_a_runs_intermediate_checkpoints(tmp_path):
    """A train.ppo run folder copied into checkpoints/ is one entry, its model.zip, not one
    per intermediate checkpoint (which a board would fly as policies of their own)."""
    import shutil

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    source = os.path.join(here, "checkpoints", "ppo_ft_forest_ctbr", "model.zip")
    (tmp_path / "ppo_run" / "checkpoints").mkdir(parents=True)
    shutil.copy(source, tmp_path / "ppo_run" / "model.zip")
    shutil.copy(source, tmp_path / "ppo_run" / "checkpoints" / "ppo_25000_steps.zip")
    specs = [e.spec for e in leaderboard.discover_policies(str(tmp_path))]
    assert specs == ["hunt", "hover", "random", f"ppo:{tmp_path / 'ppo_run' / 'model.zip'}"]


def test_discovery_leaves_the_stress_suites_adversaries_off_the_board(tmp_path, capsys):
    import shutil

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    source = os.path.join(here, "checkpoints", "ppo_ft_forest_ctbr", "model.zip")
    (tmp_path / "stress" / "ppo_adversary").mkdir(parents=True)
    shutil.copy(source, tmp_path / "stress" / "ppo_adversary" / "model.zip")
    assert [e.spec for e in leaderboard.discover_policies(str(tmp_path))] == ["hunt", "hover", "random"]
    assert capsys.readouterr().err == ""  # left out quietly, not "skipped"


def test_discovery_skips_unknown_and_corrupt_zips(tmp_path, capsys):
    (tmp_path / "notes.zip").write_bytes(b"not a zip")
    (tmp_path / "bc_broken.zip").write_bytes(b"not a zip either")
    entries = leaderboard.discover_policies(str(tmp_path))
    assert [e.spec for e in entries] == ["hunt", "hover", "random"]
    err = capsys.readouterr().err
    assert "notes.zip: no registered loader" in err and "bc_broken.zip" in err and "skipped" in err


def test_policies_flag_carries_the_checkpoint_action_type():
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    spec = "bc:" + os.path.join(here, "checkpoints", "bc_traverse_ctbr", "model.zip")
    assert leaderboard.entry_for(spec).env_kwargs == {"action_type": "ctbr"}
    spec = "ppo:" + os.path.join(here, "checkpoints", "ppo_traverse_ctbr_long", "model.zip")
    assert leaderboard.entry_for(spec).env_kwargs == {"action_type": "ctbr", "ctrl_freq": 10, "depth_rate": 10}
    assert leaderboard.entry_for("hover") == leaderboard.Entry("hover")


def test_student_cells_run_with_their_action_type(tmp_path):
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    spec = "bc:" + os.path.join(here, "checkpoints", "bc_traverse_ctbr", "model.zip")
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
    identity = record["provenance"]["policy"]
    assert identity == {"kind": "checkpoint", "sha256": file_digest(spec.partition(":")[2])}
    assert len(identity["sha256"]) == 64
    assert record["provenance"]["rates"] == {"ctrl_freq": 50.0, "depth_rate": 30.0}


def test_a_resume_runs_again_the_episodes_of_a_changed_checkpoint(tmp_path):
    """The board's --resume reuses a checkpoint's episodes only while its file is the same."""
    import shutil

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    zip_path = str(tmp_path / "student.zip")
    shutil.copy(os.path.join(here, "checkpoints", "bc_traverse_ctbr", "model.zip"), zip_path)
    out = str(tmp_path / "board")
    argv = ["--envs", "HuntTraverse-v0", "--policies", f"dagger:{zip_path}", "--episodes", "1", "--speeds", "2",
            "--env-kwargs", json.dumps({"time_limit": 0.2}), "--workers", "1", "--no-progress",
            "--no-safety-filter", "--out", out, "--resume"]  # fmt: skip
    jsonl = os.path.join(out, "episodes.jsonl")
    leaderboard.main(argv)
    leaderboard.main(argv)
    assert len(read_jsonl(jsonl)) == 1  # the same file: reused
    shutil.copy(os.path.join(here, "checkpoints", "dagger_all_ctbr", "model.zip"), zip_path)
    leaderboard.main(argv)
    first, second = (r["provenance"]["policy"]["sha256"] for r in read_jsonl(jsonl))
    assert first != second == file_digest(zip_path)


def test_a_resume_flies_filtered_episodes_of_another_filter_version_again(tmp_path, monkeypatch):
    """Filtered records carry the filter's version; a --resume reuses them only while it
    is the same, and the unfiltered ones whatever it is."""
    import policies.safety_filter as safety_filter

    out = str(tmp_path / "board")
    argv = ["--envs", "HuntForest-v0", "--policies", "random", "--episodes", "1", "--speeds", "2",
            "--env-kwargs", json.dumps({"time_limit": 0.1, "depth": False}), "--workers", "1",
            "--no-progress", "--out", out, "--resume"]  # fmt: skip
    jsonl = os.path.join(out, "episodes.jsonl")
    leaderboard.main(argv)
    records = read_jsonl(jsonl)
    assert sorted(r["safety_filter"] for r in records) == [False, True]
    versions = [r["provenance"].get("filter_version") for r in records if r["safety_filter"]]
    assert versions == [safety_filter.filter_version("thrusts")]
    assert all("filter_version" not in r["provenance"] for r in records if not r["safety_filter"])
    leaderboard.main(argv)
    assert len(read_jsonl(jsonl)) == 2  # the same version: reused
    # A new version for another action type leaves the thrusts records as they are.
    monkeypatch.setitem(safety_filter.FILTER_VERSIONS, "velocity", safety_filter.FILTER_VERSIONS["velocity"] + 1)
    leaderboard.main(argv)
    assert len(read_jsonl(jsonl)) == 2
    monkeypatch.setitem(safety_filter.FILTER_VERSIONS, "thrusts", safety_filter.FILTER_VERSIONS["thrusts"] + 1)
    leaderboard.main(argv)
    records = read_jsonl(jsonl)
    assert len(records) == 3 and sum(not r["safety_filter"] for r in records) == 1
    assert records[-1]["safety_filter"]
    assert records[-1]["provenance"]["filter_version"] == safety_filter.FILTER_VERSIONS["thrusts"]
    with pytest.raises(ValueError, match="no safety filter version for action type 'rpm'"):
        safety_filter.filter_version("rpm")


def test_figure_labels_name_checkpoints_by_file():
    from eval.plots import short_label

    assert short_label("bc:checkpoints/bc_forest_ctbr.zip + filter") == "bc_forest_ctbr + filter"
    assert short_label("ppo:checkpoints/ppo_forest_cruise/model.zip") == "ppo_forest_cruise"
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


def test_recorded_command_reads_as_typed_in_the_working_folder(tmp_path):
    """An absolute --out inside the working folder is recorded relative to it; one outside
    it, and every other argument, as given."""
    cwd = str(tmp_path / "clone")
    inside = os.path.join(cwd, "leaderboard", "standard")
    record = leaderboard.recorded_command
    assert record(["--suite", "standard", "--out", inside], cwd) == (
        "python -m eval.leaderboard --suite standard --out leaderboard/standard"
    )
    assert (
        record([f"--out={inside}/", "--resume"], cwd)
        == "python -m eval.leaderboard --out=leaderboard/standard --resume"
    )
    assert record(["--out", "/elsewhere/board"], cwd) == "python -m eval.leaderboard --out /elsewhere/board"
    assert record(["--out", cwd + "-other/board"], cwd).endswith(f"--out {cwd}-other/board")
    assert record(["--out", "runs/x", "--env-kwargs", '{"time_limit": 5}'], cwd) == (
        "python -m eval.leaderboard --out runs/x --env-kwargs '{\"time_limit\": 5}'"
    )
    assert record([], cwd) == record(None, cwd) == "python -m eval.leaderboard"
    assert leaderboard.recorded_out(cwd, cwd) == "."


def test_entries_do_not_share_their_keywords():
    a, b = leaderboard.Entry("hunt"), leaderboard.Entry("hover")
    assert a.env_kwargs == b.env_kwargs == {} and a.env_kwargs is not b.env_kwargs


def _synthetic_board():
    """Two cells of one task, one of them with a failed episode, summarised as the board does."""
    from eval.metrics import METRIC_KEYS
    from eval.summary import summarize
    from hunt_env.tasks import REWARD_VERSION

    def record(seed, outcome, status="ok", **extra):
        m = dict.fromkeys(METRIC_KEYS)
        m.update({k: outcome == k for k in ("success", "crash", "timeout")})
        m.update(outcome=outcome, termination=outcome, distance_m=10.0 + seed, velocity_mean=2.0, velocity_max=3.5)
        m.update({"return": 5.0 * seed, "reward_version": REWARD_VERSION, "min_clearance_m": 0.75}, **extra)
        m["policy_ms_mean"] = 1.5
        rec = {"seed": seed, "status": status, "wall_s": 2.0, "metrics": m if status == "ok" else None}
        return {**rec, "error": "RuntimeError: <boom> & more"} if status == "failed" else rec

    hunt = leaderboard.Cell.make("HuntForest-v0", "hunt", False, {})
    safe = leaderboard.Cell.make("HuntForest-v0", "hunt", True, {})
    summaries = {
        hunt: summarize([record(1, "success"), record(2, "success")]),
        safe: summarize(
            [
                record(1, "crash", filter_intervention_rate=0.25, filter_infeasible_rate=0.05),
                record(2, None, "failed"),
            ]
        ),
    }
    overall = [
        {
            "policy": "hunt",
            "safety_filter": f,
            "envs": ["HuntForest-v0", "HuntTraverse-v0"],
            "success": rate,
            "crash": rate,
        }
        for f, rate in ((False, {"mean": 1.0, "ci": None}), (True, {"mean": 0.0, "ci": [0.0, 0.5]}))
    ]
    sweep_rows = {"HuntForest-v0": {"hunt": [{"speed": 2.0, "rate": 1.0, "ci": [0.3, 1.0], "episodes": 2}]}}
    table_i = [
        {
            "mission": "Forest Search",
            "env": "HuntForest-v0",
            "paper": dict(zip(leaderboard.TABLE_I_COLUMNS, leaderboard.PAPER_TABLE_I["Forest Search"][1])),
            "simulation": None,
        }
    ]
    run = board_page.BoardRun(
        suite="short",
        episodes=1,
        seed_range="2000000..2000000",
        env_kwargs={"time_limit": 2.0},
        safety_filter=True,
        command="python -m eval.leaderboard --out leaderboard/x",
        episode_count=4,
        invocations=[
            {"command": None, "wall_s": 30.2, "episodes_run": 4},
            {"command": "c2", "wall_s": 1.0, "episodes_run": 0},
        ],
        workers=2,
    )
    return run, [hunt, safe], summaries, overall, sweep_rows, table_i


def test_board_page_renders_markdown_and_html(tmp_path):
    run, board, summaries, overall, sweep_rows, table_i = _synthetic_board()
    page = board_page.board_page(run, board, summaries, overall, sweep_rows, table_i)
    md = page.markdown(str(tmp_path))
    lines = md.split("\n")
    assert lines[0] == "# HUNT Gym leaderboard"
    assert lines[2].startswith("Suite `short`: 1 held-out `test` seed per cell (2000000..2000000), ")
    assert 'environment keywords {"time_limit": 2.0}; safety filter included.' in lines[2]
    assert "Command: `python -m eval.leaderboard --out leaderboard/x`; 4 episodes, " in lines[2]
    assert "wall time 31 s over 2 invocations: 30 s running 4 episodes (an earlier invocation), " in lines[2]
    assert lines[2].endswith("1 s running 0 episodes (`c2`) on this machine (2 workers).")
    assert "### Overall over Forest, Traverse (2 tasks)" in lines
    assert (
        "| 1 | hunt | 1.00 | 1.00 |" in lines
        and "| 2 | hunt + filter | 0.00 [0.00, 0.50] | 0.00 [0.00, 0.50] |" in lines
    )
    assert "## HuntForest-v0" in lines and "## Success against commanded speed" in lines
    row = next(line for line in lines if line.startswith("| hunt | 1.00 ["))
    assert row.split(" | ")[4:6] == ["0", "7.5 [5.0, 10.0]"]  # failed count, return IQM with its CI
    # The filter's figures: interventions and infeasible (brake) steps, as shares of its steps.
    assert "| hunt + filter | 11.0 | 0.75 | 2.00 / 3.50 | - / - | - / - | - | - | - | 0.25 | 0.05 | - |" in lines
    assert "Failed episodes: hunt + filter, seed 2: RuntimeError: <boom> & more" in lines
    assert "| HuntForest-v0 | hunt | 1.00 [0.30, 1.00] |" in lines
    assert "| Forest Search | simulation (HuntForest-v0): not run | - | - | - | - | - | - |" in lines
    assert "| Forest Search | field (paper Table I) | 6.52* | 9.50* | 10.63 | 31.11 | 1.90 | 11.31 |" in lines
    assert "\\* GPS velocity under canopy is unreliable due to signal degradation (paper)." in lines
    assert "| HuntForest-v0 | hunt + filter | 1.50 | - | 2.00 |" in lines
    assert "![success and crash rates per task](success_rates.png)" in lines
    assert "![success rate against commanded speed](speed_sweep.png)" in lines
    for png in ("success_rates.png", "speed_sweep.png"):
        with open(tmp_path / png, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"

    doc = page.html("HUNT Gym leaderboard")
    assert doc.startswith(
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>HUNT Gym leaderboard</title>'
    )
    assert doc.endswith("\n</body></html>\n") and doc.count("data:image/png;base64,") == 2
    assert "<h1>HUNT Gym leaderboard</h1>" in doc and "<h2>HuntForest-v0</h2>" in doc
    assert "Suite <code>short</code>: 1 held-out <code>test</code> seed per cell" in doc
    assert "RuntimeError: &lt;boom&gt; &amp; more" in doc and "<boom>" not in doc
    assert "<b>Simulation</b>: the expert (<code>hunt</code>, no filter)" in doc
    assert "<tr><td>Forest Search</td><td>field (paper Table I)</td><td>6.52*</td>" in doc


def test_board_page_says_when_the_filter_did_not_run(tmp_path):
    run, board, summaries, overall, sweep_rows, table_i = _synthetic_board()
    run = dataclasses.replace(run, safety_filter=False, env_kwargs={}, invocations=run.invocations[:1])
    md = board_page.board_page(run, board[:1], summaries, overall[:1], {}, table_i).markdown(str(tmp_path))
    header = md.split("\n")[2]
    assert "environment keywords as registered; safety filter not run (`--no-safety-filter`)." in header
    assert "4 episodes, wall time 30 s on this machine" in header
    assert "Success against commanded speed" not in md and not os.path.exists(tmp_path / "speed_sweep.png")


def _overall_from_records(success_by_cell: dict[tuple[str, str], list[bool]]):
    """``leaderboard._overall`` over hand-made records: ``{(env, policy): [success per seed]}``
    (an episode that is not a success is a crash)."""
    seeds = [1, 2, 3, 4]
    board = [leaderboard.Cell.make(env, policy, False, {}) for env, policy in success_by_cell]
    records = {}
    for cell, outcomes in zip(board, success_by_cell.values()):
        for spec, success in zip(cell.specs(seeds, 60.0), outcomes):
            records[spec.key] = {"status": "ok", "metrics": {"success": success, "crash": not success}}
    return leaderboard._overall(board, records, seeds, 60.0)


def test_overall_ranks_policies_only_beside_policies_on_the_same_tasks(tmp_path):
    F, U, T = "HuntForest-v0", "HuntUrban-v0", "HuntTraverse-v0"
    yes, half, no = [True] * 4, [True, True, False, False], [False] * 4
    overall = _overall_from_records(
        {
            (F, "hunt"): yes,
            (F, "random"): no,
            (F, "bc:forest.zip"): yes,  # on Forest only: no overall row
            (F, "dagger:a.zip"): half,
            (F, "dagger:b.zip"): yes,
            (F, "hover"): no,
            (U, "hunt"): half,
            (U, "random"): no,
            (U, "hover"): no,
            (T, "hunt"): yes,
            (T, "random"): no,
            (T, "dagger:a.zip"): yes,
            (T, "dagger:b.zip"): half,
            (T, "hover"): no,
        }
    )
    # leaderboard.json's rows keep their keys; a student's mean is over its own tasks.
    by_policy = {o["policy"]: o for o in overall}
    assert set(by_policy["hunt"]) == {"policy", "safety_filter", "envs", "success", "crash"}
    assert by_policy["hunt"]["success"]["mean"] == pytest.approx(2.5 / 3)
    assert by_policy["dagger:a.zip"]["envs"] == [F, T] and by_policy["dagger:a.zip"]["success"]["mean"] == 0.75

    groups = board_page.overall_groups(overall)
    assert [envs for envs, _ in groups] == [[F, U, T], [F, T]]
    assert [(rank, o["policy"]) for rank, o in groups[0][1]] == [(1, "hunt"), (2, "random"), (2, "hover")]
    # Two students equal on both rates share a rank.
    assert [(rank, o["policy"]) for rank, o in groups[1][1]] == [(1, "dagger:a.zip"), (1, "dagger:b.zip")]

    page = board_page.Page()
    board_page._overall_tables(page, overall)
    md = page.markdown(str(tmp_path)).split("\n")
    headings = [line for line in md if line.startswith("###")]
    assert headings == [
        "### Overall over Forest, Urban, Traverse (3 tasks)",
        "### Overall over Forest, Traverse (2 tasks)",
    ]
    first = md.index("| 2 | random | 0.00 [0.00, 0.00] | 1.00 [1.00, 1.00] |")
    second = md.index("| 1 | dagger:b.zip | 0.75 [0.50, 1.00] | 0.25 [0.00, 0.50] |")
    assert first < md.index(headings[1]) < second
    assert not any("bc:forest.zip" in line for line in md if line.startswith("|"))
    assert "their task's section compares them with every policy on that task (HuntForest-v0 (1))." in md[0]


def test_overall_section_without_a_shared_task_set(tmp_path):
    overall = _overall_from_records({("HuntForest-v0", "hunt"): [True] * 4})
    assert board_page.overall_groups(overall) == []
    page = board_page.Page()
    board_page._overall_tables(page, overall)
    md = page.markdown(str(tmp_path))
    assert "Every policy on this board was evaluated on a single task: no table." in md and "| rank |" not in md


def test_field_rows_pair_each_cell_with_its_field_cell_by_seed(tmp_path):
    F, T = "HuntForest-v0", "HuntTraverse-v0"
    seeds = [1, 2, 3, 4]
    board = [leaderboard.Cell.make(env, "hunt", False, {"time_limit": 5.0}) for env in (F, T)]
    field = [leaderboard.Cell.make(c.env, c.policy, False, {**c.env_kwargs, "realism": "field"}) for c in board]
    assert field[0].env_kwargs == {"time_limit": 5.0, "realism": "field"}
    outcomes = {  # success per seed; otherwise a crash
        board[0]: [True, True, True, True],
        field[0]: [True, False, True, False],
        board[1]: [True, True, True, False],
        field[1]: [True, True, True, False],
    }
    records = {}
    for cell, flags in outcomes.items():
        for spec, success in zip(cell.specs(seeds, 60.0), flags):
            end = "success" if success else "flip" if cell in field else "collision"
            metrics = {"success": success, "crash": not success, "termination": end}
            records[spec.key] = {"status": "ok", "metrics": metrics}
    rows = leaderboard._field_rows(board, field, records, seeds, 60.0)
    forest, traverse = rows["cells"]
    assert forest["ideal"]["success"]["mean"] == 1.0 and forest["field"]["success"]["mean"] == 0.5
    assert forest["drop"]["mean"] == 0.5 and forest["rise"]["mean"] == 0.5
    # Per-seed differences of 0 and 1: the interval lies inside [0, 1] and holds the mean.
    lo, hi = forest["drop"]["ci"]
    assert 0.0 <= lo <= 0.5 <= hi <= 1.0
    assert traverse["drop"]["mean"] == 0.0 and traverse["drop"]["ci"] == [0.0, 0.0]
    (policy,) = rows["policies"]
    assert policy["envs"] == [F, T] and policy["drop"]["mean"] == 0.25
    assert policy["ideal"]["success"]["mean"] == pytest.approx(0.875)
    assert policy["field"]["crash"]["mean"] == pytest.approx(0.375)

    page = board_page.Page()
    board_page._field_section(page, rows)
    md = page.markdown(str(tmp_path))
    assert "40 ms" in md and "20 ms command delay" in md
    assert f"| hunt | Forest, Traverse | 0.88 | 0.62 | 0.25 {board_page.fmt_ci(policy['drop']['ci'], 2)} |" in md
    assert forest["failures"] == {"ideal": {}, "field": {"flip": 2}}
    assert traverse["failures"] == {"ideal": {"collision": 1}, "field": {"flip": 1}}
    assert (
        "| Traverse | hunt | 0.75 | 0.75 | 0.00 [0.00, 0.00] | 0.25 | 0.25 | 0.00 [0.00, 0.00] | collision 1 | flip 1 |"
        in md
    )
    assert "| Forest | hunt | 1.00 | 0.50 |" in md and md.count("| - | flip 2 |") == 1


def test_field_flag_adds_a_field_cell_per_board_cell(tmp_path):
    out = str(tmp_path / "board")
    argv = ["--envs", "HuntTraverse-v0", "--policies", "hover", "--episodes", "1", "--speeds", "2"]
    argv += ["--env-kwargs", json.dumps({"time_limit": 1.0, "depth_resolution": [16, 12]})]
    content = leaderboard.main(
        argv + ["--workers", "0", "--no-progress", "--no-safety-filter", "--field", "--out", out]
    )
    assert len(content["board"]) == 1 and len(content["field"]["board"]) == 1
    assert content["field"]["board"][0]["env_kwargs"]["realism"] == "field"
    assert content["field"]["cells"][0]["policy"] == "hover"
    records = read_jsonl(os.path.join(out, "episodes.jsonl"))
    assert sorted(r["env_kwargs"].get("realism", "ideal") for r in records) == ["field", "ideal"]
    with open(os.path.join(out, "leaderboard.md")) as f:
        assert 'Field realism: every cell again under `realism="field"`' in f.read()
    # The short suite has no field section unless asked; a realism keyword and --field conflict.
    assert leaderboard.Args(suite="short").field is False and leaderboard.Args(suite="standard").field is True
    with pytest.raises(ValueError, match="--no-field"):
        leaderboard.Args(env_kwargs={"realism": "field"}, field=True)


def test_hover_flies_without_the_filter_only(tmp_path):
    """Hovering in place needs no filter: the board plans hover's unfiltered cells alone
    and the other baselines' with and without."""
    args = leaderboard.Args(envs=("HuntForest-v0",), policies=("hover", "random"), speeds=(2.0,), field=False)
    entries = [leaderboard.entry_for(p) for p in args.policies]
    board, field, sweep = leaderboard._plan(args, leaderboard.SUITES["standard"], entries, (False, True))
    assert [c.label for c in board] == ["hover", "random", "random + filter"]
    assert field == [] and sweep == {}  # the baselines do not depend on the speed


def test_only_filtered_flies_the_filtered_cells_alone(tmp_path):
    """After a filter change only the filtered cells need flying again: --only-filtered
    plans and runs those, says so on the page, and refuses --no-safety-filter."""
    out = str(tmp_path / "board")
    argv = ["--envs", "HuntForest-v0", "--policies", "random", "--episodes", "1", "--speeds", "2",
            "--env-kwargs", json.dumps({"time_limit": 0.1, "depth": False}), "--workers", "0",
            "--no-progress", "--no-field", "--out", out, "--only-filtered"]  # fmt: skip
    content = leaderboard.main(argv)
    assert [c["safety_filter"] for c in content["board"]] == [True]
    assert content["safety_filter_available"] and not content["unfiltered_available"]
    records = read_jsonl(os.path.join(out, "episodes.jsonl"))
    assert [r["safety_filter"] for r in records] == [True]
    with open(os.path.join(out, "leaderboard.md")) as f:
        assert "the cells without it not run (`--only-filtered`)" in f.read()
    with pytest.raises(ValueError, match="drop --no-safety-filter"):
        leaderboard.Args(only_filtered=True, safety_filter=False)


def test_a_row_names_its_rate_where_it_flies_at_another():
    ten = leaderboard.Cell.make("HuntTraverse-v0", "ppo:x/model.zip", True, {"ctrl_freq": 10, "action_type": "ctbr"})
    fifty = leaderboard.Cell.make("HuntTraverse-v0", "hunt", False, {})
    assert board_page.row_label(ten) == "ppo:x/model.zip + filter (10 Hz)"
    assert board_page.row_label(fifty) == "hunt"
