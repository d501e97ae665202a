"""eval.leaderboard on a tiny suite: the three pages, reproducible numbers, resume."""

import json
import os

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
    resumed.pop("timings")
    assert resumed == first
