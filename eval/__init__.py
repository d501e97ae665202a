"""HUNT Gym: eval.

Leaderboard evaluation: every policy on every task, on held-out seeds, with the paper's
metrics, confidence intervals, plots and a report.

==================  ==================================================================
``eval.run``        one policy on one environment over a seed suite (``python -m``)
``eval.leaderboard`` every env x every policy, the speed sweep, Table I (``python -m``)
``eval.report``     per-episode plots of a run (``python -m``)
``eval.rollout``    the one rollout loop and its process / Ray backends
``eval.metrics``    per-episode metrics from ground truth (definitions in its docstring)
``eval.stats``      stratified bootstrap CIs, Wilson intervals, IQM
``eval.summary``    per-cell summaries of episode records
``eval.seeds``      the disjoint train / validation / test seed suites
``eval.plots``      the figures; ``eval.io`` atomic output files; ``eval.demo`` the
                    one-episode demo (command lines: ``hunt_env.cli``)
==================  ==================================================================
"""
