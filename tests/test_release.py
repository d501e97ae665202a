"""The release's pages agree with the one board: the README's results, the model cards,
and the board's records carry the provenance the current code writes."""

import gzip
import json
import os
import re

import pytest

from eval import release
from eval.entries import discover_policies
from eval.provenance import provenance

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BOARD = os.path.join(HERE, release.BOARD_JSON)
EPISODES = os.path.join(HERE, release.BOARD_DIR, "episodes.jsonl.gz")
#: A commit hash: 7 to 40 hex digits with at least one digit and one letter (not the
#: mantissa of a number such as 8.888888888888889e-05).
HASH = re.compile(r"(?<![.\w])(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}(?![-+\w])")


def _board() -> dict:
    return release.load_board(BOARD)


def _tiny_board() -> dict:
    def summary(success, crash, n=20):
        from eval.stats import wilson_interval

        return {
            "episodes": n,
            "rates": {
                "success": {"count": success, "rate": success / n, "ci": list(wilson_interval(success, n))},
                "crash": {"count": crash, "rate": crash / n, "ci": list(wilson_interval(crash, n))},
            },
        }

    cells = [
        ("HuntForest-v0", "hunt", False, summary(19, 1)),
        ("HuntForest-v0", "hunt", True, summary(18, 0)),
        ("HuntTraverse-v0", "hunt", False, summary(20, 0)),
        ("HuntForest-v0", "dagger:checkpoints/x/model.zip", False, summary(10, 10)),
        ("HuntForest-v0", "hover", False, summary(0, 0)),
    ]
    return {
        "suite": {"episodes": 20},
        "board": [{"env": e, "policy": p, "safety_filter": f, "env_kwargs": {}, "summary": s} for e, p, f, s in cells],
        "speed_sweep": {},
        "field": None,
    }


def test_results_block_reads_the_board():
    block = release.results_block(_tiny_board())
    rows = [line for line in block.splitlines() if line.startswith("| `")]
    assert rows == [
        "| `hunt` | 0.95 [0.76, 0.99] / 0.05 | 1.00 [0.84, 1.00] / 0.00 |",
        "| `hunt` + filter | 0.90 [0.70, 0.97] / 0.00 | - |",
        "| `hover` | 0.00 [0.00, 0.16] / 0.00 | - |",
        "| `dagger:x` | 0.50 [0.30, 0.70] / 0.50 | - |",
    ]
    assert "| policy | HuntForest-v0 | HuntTraverse-v0 |" in block
    assert "speed_sweep.png" not in block  # no sweep on this board, no figure


def test_update_readme_rewrites_only_between_the_markers(tmp_path):
    board = tmp_path / "leaderboard.json"
    board.write_text(json.dumps(_tiny_board()))
    readme = tmp_path / "README.md"
    readme.write_text(f"# Title\n\n{release.README_START}\nold table\n{release.README_END}\n\n## After\n")
    assert release.update_readme(str(readme), str(board))
    text = readme.read_text()
    assert text.startswith("# Title\n\n") and text.endswith(f"{release.README_END}\n\n## After\n")
    assert release.readme_block_of(text) == release.results_block(_tiny_board(), str(tmp_path))
    assert not release.update_readme(str(readme), str(board))  # current: nothing written
    readme.write_text("# no markers\n")
    with pytest.raises(ValueError, match="lacks the results markers"):
        release.update_readme(str(readme), str(board))


def test_readme_results_equal_the_board():
    with open(os.path.join(HERE, "README.md")) as f:
        text = f.read()
    assert release.readme_block_of(text) == release.results_block(_board()), (
        "README.md's results differ from docs/leaderboard/leaderboard.json: run python -m eval.report --readme"
    )


def test_readme_is_short_and_names_no_commit():
    with open(os.path.join(HERE, "README.md")) as f:
        text = f.read()
    assert len(text.splitlines()) <= 200
    assert HASH.findall(text) == []
    for page in os.listdir(os.path.join(HERE, "docs")):
        if page.endswith(".md"):
            with open(os.path.join(HERE, "docs", page)) as f:
                assert HASH.findall(f.read()) == [], page


def test_every_model_card_is_written_from_the_board():
    board = _board()
    checkpoints = os.path.join(HERE, "checkpoints")
    names = release.shipped_names(checkpoints)
    assert len(names) == 6
    for name in names:
        folder = os.path.join(checkpoints, name)
        with open(os.path.join(folder, release.CARD_FACTS)) as f:
            facts = json.load(f)
        with open(os.path.join(folder, "README.md")) as f:
            card = f.read()
        cwd = os.getcwd()
        os.chdir(HERE)  # the card names its files as a user types them in the repository
        try:
            expected = release.model_card(name, facts, board)
        finally:
            os.chdir(cwd)
        assert card == expected, f"{folder}/README.md differs from the board: run python -m eval.report --model-cards"
        assert card.startswith("---\nlibrary_name: stable-baselines3\n") and "model-index:" in card


def _records() -> list[dict]:
    with gzip.open(EPISODES, "rt") as f:
        return [json.loads(line) for line in f if line.strip()]


def test_every_board_record_has_current_provenance():
    records = _records()
    board = _board()
    n = board["suite"]["episodes"]
    assert all(c["summary"]["episodes"] == n for c in board["board"])
    assert len(records) >= n * len(board["board"])
    stale = [
        r["key"]
        for r in records
        if r.get("provenance") != provenance(r["env"], r["env_kwargs"], r["policy"], r["safety_filter"])
    ]
    assert stale == [], f"{len(stale)} records of another provenance, e.g. {stale[:2]}"
    assert all(r["status"] == "ok" for r in records)


def test_every_shipped_policy_has_its_cells_on_the_board():
    board = _board()
    cells = {(c["env"], c["policy"], c["safety_filter"]) for c in board["board"]}
    cwd = os.getcwd()
    os.chdir(HERE)
    try:
        shipped = [e for e in discover_policies("checkpoints") if ":" in e.spec]
    finally:
        os.chdir(cwd)
    assert len(shipped) == 6
    for entry in shipped:
        for env in entry.envs:
            for worn in (False, True):
                assert (env, entry.spec, worn) in cells, (env, entry.spec, worn)
    # flown as trained: the 10 Hz run's cells at 10 Hz
    (ppo,) = [c for c in board["board"] if "ppo_traverse_ctbr_long" in c["policy"] and not c["safety_filter"]]
    assert ppo["env_kwargs"]["ctrl_freq"] == 10 and ppo["env_kwargs"]["depth_rate"] == 10
