"""The paper's field figures that the leaderboard sets beside the simulation.

Table I of the paper (field data): per mission, velocity [m/s], effort (specific force)
[m/s^2] and pitch [deg], each the mean and the max over the flight.  The column names are
the metric keys of :mod:`eval.metrics` that the simulation reports for the same figures.
"""

from __future__ import annotations

from eval.metrics import FLIGHT_KEYS

__all__ = ["TABLE_I_COLUMNS", "PAPER_TABLE_I", "PAPER_STARRED", "STARRED_NOTE"]

#: The simulation's figures over the flight phase (:mod:`eval.metrics`, ``flight_*``):
#: from take-off on, not the hover before it, as a flight log from the field would be.
TABLE_I_COLUMNS = FLIGHT_KEYS

#: Mission -> (the task that flies it, its Table I values in :data:`TABLE_I_COLUMNS` order).
PAPER_TABLE_I = {
    "Urban Search": ("HuntUrban-v0", (8.85, 12.8, 10.31, 22.35, 2.00, 15.30)),
    "Urban Pursuit": ("HuntPursuit-v0", (7.72, 11.4, 10.69, 15.49, 6.03, 19.74)),
    "Forest Search": ("HuntForest-v0", (6.52, 9.50, 10.63, 31.11, 1.90, 11.31)),
}

#: (mission, column) pairs the paper stars: GPS under canopy is unreliable.
PAPER_STARRED = {("Forest Search", "flight_velocity_mean"), ("Forest Search", "flight_velocity_max")}
STARRED_NOTE = "GPS velocity under canopy is unreliable due to signal degradation (paper)."
