"""HUNT Gym: eval.

Leaderboard evaluation: every policy on every task, on held-out seeds, with the paper's
metrics, confidence intervals, plots and a report.

======================  ==============================================================
``eval.run``            one policy on one environment over a seed suite (``python -m``)
``eval.leaderboard``    every env x every policy, the speed sweep, Table I (``python -m``)
``eval.board_page``     the leaderboard's page as Markdown and self-contained HTML
``eval.entries``        the policies a board runs: baselines and shipped checkpoints
``eval.paper``          the paper's Table I field figures
``eval.options``        the command-line options ``eval.run`` and ``eval.leaderboard``
                        share (command lines: ``hunt_env.cli``)
``eval.report``         per-episode plots of a run (``python -m``)
``eval.expert_quality`` the HUNT expert's closed-loop quality suite (``python -m``)
``eval.rollout``        the one rollout loop; ``eval.backends`` its process / Ray
                        backends; ``eval.trajectory`` the per-step trace
``eval.metrics``        per-episode metrics from ground truth (definitions in its docstring)
``eval.stats``          stratified bootstrap CIs, Wilson intervals, IQM
``eval.summary``        per-cell summaries of episode records
``eval.seeds``          the disjoint train / validation / test seed suites
``eval.plots``          the figures; ``eval.io`` atomic output files; ``eval.demo`` the
                        one-episode demo (``python -m``)
======================  ==============================================================
"""
