"""train.evaluate: one policy on validation seeds, and --select naming the best of several
on the same seeds."""

from __future__ import annotations

import json

import pytest

from train import evaluate

KWARGS = ["--env", "HuntForest-v0", "--action-type", "ctbr", "--env-kwargs", json.dumps({"time_limit": 3.0})]


def test_select_names_the_policy_that_crashes_least_at_equal_success(tmp_path):
    """Hover times out (no success, no crash); random actions crash: hover is selected,
    both flew the same validation seeds, and the JSON on disk is the result."""
    out = tmp_path / "select.json"
    result = evaluate.main([*KWARGS, "--episodes", "2", "--workers", "1", "--no-progress",
                            "--select", "random,hover", "--out", str(out)])  # fmt: skip
    by = result["by_policy"]
    assert list(by) == ["random", "hover"]
    assert set(by["hover"]["outcomes"]) == set(by["random"]["outcomes"])  # the same seeds
    assert min(int(s) for s in by["hover"]["outcomes"]) >= 1_000_000  # validation, not test
    assert by["hover"]["crashes"] == 0 and by["random"]["crashes"] == 2
    assert result["selection"]["selected"] == "hover"
    hover = result["selection"]["candidates"][1]
    assert hover["policy"] == "hover" and hover["success_rate"] == 0.0
    assert hover["success_ci95"][0] == 0.0 and 0.6 < hover["success_ci95"][1] < 0.7  # Wilson, 0 of 2
    assert json.loads(out.read_text())["selection"]["selected"] == "hover"


def test_select_breaks_ties_by_the_listed_order():
    same = {"success_rate": 0.5, "crashes": 1, "episodes": 4}
    better = {"success_rate": 0.5, "crashes": 0, "episodes": 4}
    assert evaluate.select({"a": same, "b": dict(same)})["selected"] == "a"
    assert evaluate.select({"a": same, "b": better})["selected"] == "b"
    assert evaluate.select({"a": same, "b": better, "c": {**same, "success_rate": 0.75}})["selected"] == "c"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--select", "hover,hover"], "--select lists a policy twice"),
        (["--select", "hover,random", "--compare-filter"], "--select compares policies as they are"),
    ],
)
def test_bad_select_names_the_problem(extra, message, capsys):
    with pytest.raises(SystemExit):
        evaluate.main([*KWARGS, *extra])
    assert message in capsys.readouterr().err
