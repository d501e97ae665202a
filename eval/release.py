"""The pages written from the board: the README's results block and the model cards.

Every figure a user reads outside the board's own pages is written here, from
``docs/leaderboard/leaderboard.json``, never typed:

* :func:`results_block`: the README's results table (success rate with its Wilson 95%
  interval / crash rate, per policy and task, with and without the safety filter) and
  its speed-sweep figure; :func:`update_readme` rewrites the block between
  :data:`README_START` and :data:`README_END`.
* :func:`model_card`: a shipped policy's ``checkpoints/<name>/README.md``, from its
  hand-written facts (``card.json``: what it is, how it was trained, the commands that
  rebuild it, wall time, machine, data) and its board figures, with Hugging Face
  ``model-index`` metadata.

``python -m eval.report --readme`` and ``--model-cards`` run them; tests fail when a
written page and the board disagree.
"""

from __future__ import annotations

import json
import os

from eval.io import write_text_atomic

__all__ = [
    "BOARD_JSON",
    "README_START",
    "README_END",
    "CARD_FACTS",
    "load_board",
    "results_block",
    "update_readme",
    "readme_block_of",
    "model_card",
    "write_model_cards",
    "shipped_names",
]

BOARD_DIR = os.path.join("docs", "leaderboard")
BOARD_JSON = os.path.join(BOARD_DIR, "leaderboard.json")
README_START = "<!-- results:start (written by python -m eval.report --readme; do not edit) -->"
README_END = "<!-- results:end -->"
#: The hand-written facts of a shipped policy, beside its ``model.zip``.
CARD_FACTS = "card.json"
CARD_KEYS = ("title", "family", "summary", "architecture", "interface", "tasks", "rebuild", "wall_time", "machine")


def load_board(path: str = BOARD_JSON) -> dict:
    """The board's ``leaderboard.json``; a ``FileNotFoundError`` says how to make one."""
    if not os.path.isfile(path):
        raise FileNotFoundError(
            f"no board at {path}: run python -m eval.leaderboard --suite standard --out {BOARD_DIR}"
        )
    with open(path) as f:
        return json.load(f)


def _name(policy: str) -> str:
    """``dagger:checkpoints/dagger_all_ctbr/model.zip`` -> ``dagger_all_ctbr``."""
    from eval.plots import short_label

    return short_label(policy)


def _cell_text(summary: dict) -> str:
    s, c = summary["rates"]["success"], summary["rates"]["crash"]
    ci = "" if s.get("ci") is None else f" [{s['ci'][0]:.2f}, {s['ci'][1]:.2f}]"
    return f"{s['rate']:.2f}{ci} / {c['rate']:.2f}"


def _policies(board: dict) -> list[str]:
    """Board policies in reading order: the expert and baselines, then the checkpoints."""
    seen = list(dict.fromkeys(c["policy"] for c in board["board"]))
    from eval.entries import BASELINES

    return sorted(seen, key=lambda p: (BASELINES.index(p) if p in BASELINES else len(BASELINES), _name(p)))


def results_block(board: dict, board_dir: str = BOARD_DIR) -> str:
    """The README's results: one table and one figure, from ``board`` (the content of
    ``leaderboard.json`` in ``board_dir``)."""
    envs = list(dict.fromkeys(c["env"] for c in board["board"]))
    cells = {(c["env"], c["policy"], c["safety_filter"]): c["summary"] for c in board["board"]}
    n = board["suite"]["episodes"]
    field = "the field section " if board.get("field") else ""
    lines = [
        f"Success rate [Wilson 95% interval] / crash rate on {n} held-out test seeds per cell, at each task's "
        "commanded speed, ideal realism, control at 50 Hz unless the row names its rate: a checkpoint flies the "
        "tasks it was trained on, at the rates it was trained at. Crash: collision, floor strike, flip or leaving "
        f"the map. Every cell, {field}and each episode: [the board]({board_dir}/leaderboard.md).",
        "",
        "| policy | " + " | ".join(envs) + " |",
        "|---|" + "---|" * len(envs),
    ]
    from eval.board_page import rate_suffix

    rates = {c["policy"]: rate_suffix(c["env_kwargs"]) for c in board["board"]}
    for policy in _policies(board):
        for worn in (False, True):
            row = [cells.get((e, policy, worn)) for e in envs]
            if not any(row):
                continue
            label = f"`{_name(policy)}`" + rates[policy] + (" + filter" if worn else "")
            lines.append(f"| {label} | " + " | ".join("-" if s is None else _cell_text(s) for s in row) + " |")
    if board.get("speed_sweep"):
        lines += ["", f"![success rate against commanded speed]({board_dir}/speed_sweep.png)"]
    return "\n".join(lines)


def readme_block_of(text: str) -> str:
    """What stands between the README's two markers; a ``ValueError`` when they are missing."""
    start, end = text.find(README_START), text.find(README_END)
    if start < 0 or end < start:
        raise ValueError(f"the README lacks the results markers {README_START!r} ... {README_END!r}")
    return text[start + len(README_START) : end].strip("\n")


def update_readme(readme: str = "README.md", board_path: str = BOARD_JSON) -> bool:
    """Rewrite the README's results block from the board; ``True`` when it changed."""
    with open(readme) as f:
        text = f.read()
    old = readme_block_of(text)
    new = results_block(load_board(board_path), os.path.dirname(board_path) or ".")
    if old == new:
        return False
    start = text.index(README_START) + len(README_START)
    write_text_atomic(readme, text[:start] + "\n" + new + "\n" + text[text.index(README_END) :])
    return True


# --------------------------------------------------------------------------- model cards
def shipped_names(checkpoints: str = "checkpoints") -> list[str]:
    """The shipped policies: the folders of ``checkpoints`` holding a ``model.zip``."""
    return sorted(d for d in os.listdir(checkpoints) if os.path.isfile(os.path.join(checkpoints, d, "model.zip")))


def _read_facts(folder: str) -> dict:
    path = os.path.join(folder, CARD_FACTS)
    with open(path) as f:
        facts = json.load(f)
    missing = [k for k in CARD_KEYS if k not in facts]
    if missing:
        raise ValueError(f"{path}: missing {missing}; a card needs {list(CARD_KEYS)}")
    return facts


def _rows_of(board: dict, spec_path: str) -> list[dict]:
    """The board and field cells of the checkpoint at ``spec_path``, as dicts."""
    out = []
    sections = [("ideal", board["board"])] + ([("field", board["field"]["board"])] if board.get("field") else [])
    for realism, cells in sections:
        for c in cells:
            if c["policy"].partition(":")[2] == spec_path:
                out.append({"realism": realism, **c})
    return out


def _yaml_str(s: str) -> str:
    return json.dumps(s)  # a JSON string is a YAML double-quoted scalar


def model_card(name: str, facts: dict, board: dict, checkpoints: str = "checkpoints") -> str:
    """The model card (``README.md``) of the shipped policy ``name``: front matter with
    ``model-index`` (success and crash rates per task, ideal realism, without the filter;
    from ``board``), then what it is, its figures, how to load it and how to rebuild it."""
    spec_path = f"{checkpoints}/{name}/model.zip"
    rows = _rows_of(board, spec_path)
    if not rows:
        raise ValueError(f"the board has no cell of {spec_path}: fly it (python -m eval.leaderboard --resume)")
    n = board["suite"]["episodes"]
    prefix = next(c["policy"] for c in rows).partition(":")[0]
    head = [
        "---",
        "library_name: stable-baselines3",
        "tags:",
        *[f"- {t}" for t in ("reinforcement-learning", "imitation-learning", "quadrotor", "hunt-gym", facts["family"])],
        "model-index:",
        f"- name: {name}",
        "  results:",
    ]
    for r in rows:
        if r["realism"] != "ideal" or r["safety_filter"]:
            continue
        rates = r["summary"]["rates"]
        head += [
            "  - task:",
            "      type: reinforcement-learning",
            "      name: reinforcement-learning",
            "    dataset:",
            f"      name: {r['env']}",
            f"      type: {r['env']}",
            "    metrics:",
            "    - type: success_rate",
            f"      value: {rates['success']['rate']:.2f}",
            f"      name: {_yaml_str(f'success rate ({n} test seeds)')}",
            "    - type: crash_rate",
            f"      value: {rates['crash']['rate']:.2f}",
            f"      name: {_yaml_str(f'crash rate ({n} test seeds)')}",
        ]
    head.append("---")
    interface = facts["interface"]
    body = [
        f"# {name}",
        "",
        f"{facts['title']}.",
        "",
        facts["summary"],
        "",
        f"- Architecture: {facts['architecture']}",
        f"- Interface: `action_type={interface.get('action_type')!r}`, control at {interface.get('ctrl_freq')} Hz, "
        f"depth at {interface.get('depth_rate')} Hz (the board and `eval.run` fly it so)",
        f"- Tasks: {', '.join(facts['tasks'])}",
        f"- Data: {facts.get('data') or 'not recorded'}",
        "",
        "## Results",
        "",
        f"From the board ([docs/leaderboard](../../docs/leaderboard/leaderboard.md)), {n} held-out test seeds "
        "per cell, at each task's commanded speed. Success rate [Wilson 95% interval] / crash rate.",
        "",
        "| task | realism | without the filter | with the filter |",
        "|---|---|---|---|",
    ]
    by = {(r["env"], r["realism"], r["safety_filter"]): r["summary"] for r in rows}
    for env, realism in dict.fromkeys((r["env"], r["realism"]) for r in rows):
        cols = [by.get((env, realism, worn)) for worn in (False, True)]
        body.append(f"| {env} | {realism} | " + " | ".join("-" if s is None else _cell_text(s) for s in cols) + " |")
    env0 = facts["tasks"][0]
    kwargs = ", ".join(f"{k}={json.dumps(v)}" for k, v in interface.items())  # as ruff formats it
    from policies.learned import read_meta

    recurrent = ((read_meta(spec_path) or {}).get("student") or {}).get("recurrent")
    loader = "sb3_contrib.RecurrentPPO" if recurrent else "stable_baselines3.PPO"
    body += [
        "",
        "## Use",
        "",
        "```python",
        "import gymnasium as gym",
        "import hunt_env, policies",
        "",
        f'env = gym.make("{env0}", {kwargs})',
        f'policy = policies.load("{prefix}:{spec_path}", env)',
        "obs, info = env.reset(seed=0)",
        "policy.reset(0)",
        "action = policy.act(obs)",
        "```",
        "",
        f'The zip is an ordinary SB3 zip: `{loader}.load("{spec_path}")` gives the same action on the flattened '
        "observation (`hunt_env.FlattenHuntObservation`); observation normalisation and the action offset live "
        "inside the network.",
        "",
        "## Rebuild",
        "",
        f"Wall time: {facts['wall_time']}. Machine: {facts['machine']}.",
        "",
        "```bash",
        *facts["rebuild"],
        "```",
    ]
    if facts.get("notes"):
        body += ["", facts["notes"]]
    return "\n".join(head + [""] + body) + "\n"


def write_model_cards(board_path: str = BOARD_JSON, checkpoints: str = "checkpoints") -> list[str]:
    """Write every shipped policy's ``README.md`` from its ``card.json`` and the board;
    return the paths written."""
    board = load_board(board_path)
    written = []
    for name in shipped_names(checkpoints):
        folder = os.path.join(checkpoints, name)
        path = os.path.join(folder, "README.md")
        write_text_atomic(path, model_card(name, _read_facts(folder), board, checkpoints))
        written.append(path)
    return written
