"""eval.plots: the speed sweep's small multiples (one row per task, one panel per family)."""

import numpy as np
import pytest

from eval.plots import plot_speed_sweep, policy_family, to_png

FOREST, TRAVERSE = "HuntForest-v0", "HuntTraverse-v0"
SPEEDS = (2.0, 4.0, 6.0, 8.0)


def _curve(rates):
    return [{"speed": s, "rate": r, "ci": [max(0.0, r - 0.2), min(1.0, r + 0.2)]} for s, r in zip(SPEEDS, rates)]


EXPERT_RATES = {FOREST: [0.95, 0.9, 0.65, 0.35], TRAVERSE: [1.0, 0.95, 0.65, 0.15]}


def _board_curves(labels_by_env):
    return {
        env: {
            label: _curve(EXPERT_RATES[env] if label == "hunt" else [0.1 * (k % 10)] * 4)
            for k, label in enumerate(labels)
        }
        for env, labels in labels_by_env.items()
    }


@pytest.mark.parametrize(
    "label, family",
    [
        ("hunt", "expert"),
        ("hunt + filter", "expert"),
        ("bc:checkpoints/bc_forest_ctbr.zip", "distilled students"),
        ("dagger:checkpoints/dagger_traverse_ctbr.zip + filter", "distilled students"),
        ("recurrent:checkpoints/recurrent_forest_velocity.zip", "distilled students"),
        ("ppo:checkpoints/ppo_forest_cruise/model.zip", "PPO"),
        ("hover + filter", "baselines"),
        ("random", "baselines"),
        ("mypkg.pilots:Pilot", "other"),
    ],
)
def test_policy_family_from_the_label(label, family):
    assert policy_family(label) == family


def _panel(fig, env, family):
    (ax,) = [ax for ax in fig.axes if ax.get_title() == f"{env}: {family}"]
    return ax


def _line(ax, gid):
    return next((line for line in ax.get_lines() if line.get_gid() == gid), None)


def test_one_row_per_task_one_panel_per_family_with_the_expert_in_each():
    forest = ["hunt", "hunt + filter", "hover", "random", "bc:checkpoints/bc_forest_ctbr.zip"]
    forest += ["bc:checkpoints/bc_forest_ctbr.zip + filter", "ppo:checkpoints/ppo_forest_cruise/model.zip"]
    traverse = ["hunt", "hunt + filter", "hover", "dagger:checkpoints/dagger_traverse_ctbr.zip"]
    fig = plot_speed_sweep(_board_curves({FOREST: forest, TRAVERSE: traverse}))
    families = ["expert", "distilled students", "PPO", "baselines"]
    assert len(fig.axes) == 2 * 4
    assert [ax.get_title() for ax in fig.axes] == [f"{e}: {f}" for e in (FOREST, TRAVERSE) for f in families]

    for env in (FOREST, TRAVERSE):
        expert = _line(_panel(fig, env, "expert"), "hunt")
        np.testing.assert_allclose(expert.get_ydata(), EXPERT_RATES[env])
        assert _line(_panel(fig, env, "expert"), "expert-reference") is None  # drawn in colour there
        for family in families[1:]:
            ref = _line(_panel(fig, env, family), "expert-reference")
            np.testing.assert_allclose(ref.get_xdata(), SPEEDS)
            np.testing.assert_allclose(ref.get_ydata(), EXPERT_RATES[env])
            assert ref.get_color() == "#9e9e9e" and ref.get_linewidth() < 1.0

    # Each policy in its family's panel only, the filter dashed.
    students = _panel(fig, FOREST, "distilled students")
    assert _line(students, "bc:checkpoints/bc_forest_ctbr.zip").get_linestyle() == "-"
    assert _line(students, "bc:checkpoints/bc_forest_ctbr.zip + filter").get_linestyle() == "--"
    assert _line(_panel(fig, FOREST, "baselines"), "bc:checkpoints/bc_forest_ctbr.zip") is None
    legend = [t.get_text() for t in students.get_legend().get_texts()]
    assert legend == ["hunt (reference)", "bc_forest_ctbr", "bc_forest_ctbr + filter"]
    # No PPO on Traverse: the panel says so and still shows the reference.
    ppo = _panel(fig, TRAVERSE, "PPO")
    assert [t.get_text() for t in ppo.texts] == ["no PPO policy\non this task"]
    assert _line(ppo, "expert-reference") is not None
    assert to_png(fig)[:8] == b"\x89PNG\r\n\x1a\n"


def test_one_policy_is_one_panel_per_task():
    fig = plot_speed_sweep(_board_curves({FOREST: ["hunt"], TRAVERSE: ["hunt"]}))
    assert [ax.get_title() for ax in fig.axes] == [f"{FOREST}: expert", f"{TRAVERSE}: expert"]
    to_png(fig)


def test_without_the_expert_no_reference_is_drawn():
    fig = plot_speed_sweep(_board_curves({FOREST: ["dagger:d.zip", "random"]}))
    assert len(fig.axes) == 2
    assert all(_line(ax, "expert-reference") is None for ax in fig.axes)


def test_twenty_policies_stay_small_multiples():
    labels = ["hunt", "hunt + filter", "hover", "random", "mypkg.pilots:Pilot"]
    labels += [f"{p}:checkpoints/{p}_{k}.zip" for p in ("bc", "dagger", "ppo") for k in range(5)]
    assert len(labels) == 20
    fig = plot_speed_sweep(_board_curves({FOREST: labels, TRAVERSE: labels[:12]}))
    assert len(fig.axes) == 2 * 5  # expert, students, PPO, baselines, other
    assert max(len(ax.get_legend().get_texts()) for ax in fig.axes) == 1 + 10  # reference + the 10 students
    assert to_png(fig)[:8] == b"\x89PNG\r\n\x1a\n"


def test_flown_speed_panels_draw_the_speed_flown_and_the_success_at_speed():
    """Old records (no flown speed) give no figure; new ones draw success against the
    cell's mean cruise speed flown, and the success at speed against the command."""
    from eval.plots import has_flown_speed, plot_flown_speed

    old = {FOREST: {"hunt": [{"speed": 8.0, "rate": 0.5, "ci": [0.3, 0.7], "episodes": 20}]}}
    assert not has_flown_speed(old)
    at = {"count": 4, "rate": 0.2, "ci": [0.08, 0.42]}
    new = {
        FOREST: {
            "hunt": [
                {"speed": 4.0, "rate": 0.9, "ci": [0.7, 0.97], "flown_mean": 3.6, "flown_p90": 3.9, "at_speed": at},
                {"speed": 8.0, "rate": 0.5, "ci": [0.3, 0.7], "flown_mean": 5.4, "flown_p90": 6.1, "at_speed": at},
            ]
        }
    }
    assert has_flown_speed(new)
    fig = plot_flown_speed(new)
    flown_ax, at_ax = fig.axes[:2]
    (line,) = flown_ax.get_lines()
    assert list(line.get_xdata()) == [3.6, 5.4] and list(line.get_ydata()) == [0.9, 0.5]
    (bars,) = at_ax.containers
    assert list(bars.lines[0].get_ydata()) == [0.2, 0.2] and list(bars.lines[0].get_xdata()) == [4.0, 8.0]
    assert to_png(fig)[:8] == b"\x89PNG\r\n\x1a\n"
