"""Board records carry their provenance, and ``--resume`` reuses exactly the records
whose provenance the current code would write again."""

import dataclasses
import json
import os

import pytest

from controllers.hunt import HuntExpert
from eval import leaderboard
from eval.io import read_jsonl
from eval.provenance import build_info, config_digest, policy_identity, provenance

ARGV = ["--envs", "HuntForest-v0,HuntTraverse-v0", "--policies", "hunt,hover", "--episodes", "1",
        "--speeds", "2", "--env-kwargs", json.dumps({"time_limit": 0.1, "depth": False}),
        "--workers", "1", "--no-progress", "--no-safety-filter", "--resume"]  # fmt: skip


def _board(tmp_path):
    out = str(tmp_path / "board")
    leaderboard.main([*ARGV, "--out", out])
    return os.path.join(out, "episodes.jsonl"), out


def _cells(records) -> list[tuple[str, str]]:
    return [(r["env"], r["policy"]) for r in records]


def test_every_record_carries_what_decides_its_outcome(tmp_path):
    jsonl, _ = _board(tmp_path)
    records = read_jsonl(jsonl)
    assert sorted(_cells(records)) == sorted(
        (e, p) for e in ("HuntForest-v0", "HuntTraverse-v0") for p in ("hunt", "hover")
    )
    for r in records:
        assert r["provenance"] == provenance(r["env"], r["env_kwargs"], r["policy"], r["safety_filter"])
        assert r["provenance"]["task_version"] == 1 and r["provenance"]["realism"] == "ideal"
        assert r["provenance"]["rates"] == {"ctrl_freq": 50.0, "depth_rate": 30.0}
        assert r["build"] == build_info() and r["build"]["package_version"]
    hunt = {r["env"]: r["provenance"]["policy"] for r in records if r["policy"] == "hunt"}
    # the expert's identity is the configuration it builds for the task (Traverse flies
    # the free-space heading), so the two tasks' hashes differ
    assert hunt["HuntForest-v0"]["config_sha256"] == config_digest(HuntExpert.config_for("HuntForest-v0"))
    assert hunt["HuntForest-v0"]["config_sha256"] != hunt["HuntTraverse-v0"]["config_sha256"]


def test_changing_the_expert_reruns_exactly_the_expert_cells(tmp_path, monkeypatch):
    jsonl, _ = _board(tmp_path)
    assert len(read_jsonl(jsonl)) == 4
    _board(tmp_path)
    assert len(read_jsonl(jsonl)) == 4  # nothing changed: every record reused
    original = HuntExpert.config_for

    def changed(task_name, **overrides):  # as if a default of the expert had moved
        config = original(task_name, **overrides)
        return dataclasses.replace(config, nmpc=dataclasses.replace(config.nmpc, cbf_rate=config.nmpc.cbf_rate + 1))

    monkeypatch.setattr(HuntExpert, "config_for", staticmethod(changed))
    _board(tmp_path)
    rerun = read_jsonl(jsonl)[4:]
    assert sorted(_cells(rerun)) == [("HuntForest-v0", "hunt"), ("HuntTraverse-v0", "hunt")]


def test_bumping_a_task_version_reruns_exactly_that_tasks_cells(tmp_path, monkeypatch):
    from hunt_env import tasks

    jsonl, out = _board(tmp_path)
    monkeypatch.setitem(tasks.TASK_VERSIONS, "HuntTraverse-v0", tasks.TASK_VERSIONS["HuntTraverse-v0"] + 1)
    _board(tmp_path)
    rerun = read_jsonl(jsonl)[4:]
    assert sorted(_cells(rerun)) == [("HuntTraverse-v0", "hover"), ("HuntTraverse-v0", "hunt")]
    assert all(r["provenance"]["task_version"] == 2 for r in rerun)
    # the board is built from the current records only
    with open(os.path.join(out, "leaderboard.json")) as f:
        assert json.load(f)["timings"]["invocations"][-1]["episodes_run"] == 2


def test_a_record_without_provenance_is_not_reused(tmp_path):
    """A record of an older board (no provenance) is flown again, never trusted."""
    jsonl, _ = _board(tmp_path)
    records = read_jsonl(jsonl)
    with open(jsonl, "w") as f:
        for r in records:
            r.pop("provenance")
            f.write(json.dumps(r) + "\n")
    _board(tmp_path)
    assert len(read_jsonl(jsonl)) == 8


def test_policy_identities():
    assert policy_identity("random", "HuntForest-v0")["kind"] == "baseline"
    assert policy_identity("hover", "HuntForest-v0") != policy_identity("random", "HuntForest-v0")
    tuned = policy_identity('hunt:{"nmpc": {"cbf_rate": 3.0}}', "HuntForest-v0")
    assert tuned["kind"] == "expert" and tuned != policy_identity("hunt", "HuntForest-v0")
    assert policy_identity("mypkg.pilots:Pilot", "HuntForest-v0") == {"kind": "spec", "spec": "mypkg.pilots:Pilot"}
    with pytest.raises(ValueError, match="unknown NmpcConfig field"):
        policy_identity('hunt:{"nmpc": {"no_such": 1}}', "HuntForest-v0")
    teacher = policy_identity("hunt_oracle", "HuntForest-v0")
    assert teacher["kind"] == "privileged" and len(teacher["config_sha256"]) == 64
    assert policy_identity('hunt_oracle:{"column_points": 5}', "HuntForest-v0") != teacher
    assert policy_identity('hunt_oracle:{"nmpc": {"r_safe": 0.5}}', "HuntForest-v0") != teacher


def test_rates_are_the_ones_flown():
    p = provenance("HuntTraverse-v0", {"ctrl_freq": 10, "depth_rate": 10, "realism": "field"}, "hover", True)
    assert p["rates"] == {"ctrl_freq": 10.0, "depth_rate": 10.0} and p["realism"] == "field"
    assert p["filter_version"] >= 1


def test_a_board_resumes_from_its_packed_episodes(tmp_path):
    """The shipped board keeps its episodes as episodes.jsonl.gz: --resume unpacks it and
    flies nothing that is current."""
    import gzip

    jsonl, out = _board(tmp_path)
    with open(jsonl, "rb") as f, gzip.open(jsonl + ".gz", "wb") as g:
        g.write(f.read())
    os.remove(jsonl)
    _board(tmp_path)
    assert len(read_jsonl(jsonl)) == 4
    with open(os.path.join(out, "leaderboard.json")) as f:
        assert json.load(f)["timings"]["invocations"][-1]["episodes_run"] == 0


def test_the_page_states_the_records_provenance(tmp_path):
    from hunt_env import __version__

    _, out = _board(tmp_path)
    with open(os.path.join(out, "leaderboard.json")) as f:
        summary = json.load(f)["provenance"]
    assert summary["task_versions"] == {"HuntForest-v0": 1, "HuntTraverse-v0": 1}
    assert summary["filter_versions"] == {}  # --no-safety-filter: none worn
    assert [b["package_version"] for b in summary["builds"]] == [__version__]
    with open(os.path.join(out, "leaderboard.md")) as f:
        page = f.read()
    assert "Task versions: Forest 1, Traverse 1; filter versions: none worn; flown by hunt-gym 1.0.0" in page


def test_the_summary_keeps_the_field_and_low_rate_filters_versions_apart():
    from eval.leaderboard import provenance_summary

    records = [
        {
            "env": "HuntForest-v0",
            "env_kwargs": {"action_type": "ctbr", **kw},
            "provenance": provenance("HuntForest-v0", {"action_type": "ctbr", **kw}, "hover", True),
        }  # fmt: skip
        for kw in ({}, {"realism": "field"}, {"ctrl_freq": 10}, {"ctrl_freq": 10, "realism": "field"})
    ]
    assert provenance_summary(records)["filter_versions"] == {
        "ctbr (field)": 14,
        "ctbr (field, 10 Hz)": 15,
        "ctbr (ideal)": 10,
        "ctbr (ideal, 10 Hz)": 11,
    }
