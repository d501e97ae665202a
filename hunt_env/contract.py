"""The observation contract: field layouts every consumer of an observation relies on.

Observation (``gymnasium.spaces.Dict``), all float32:

=================  =========  ===========================================================
key                shape      meaning (frame, unit)
=================  =========  ===========================================================
``attitude``       (4,)       ``q_RB`` scalar first; roll/pitch w.r.t. gravity, yaw w.r.t.
                              the take-off heading (drifts slowly)
``gyro``           (3,)       body rate ``omega_B`` [rad/s] (noise + bias)
``accel``          (3,)       specific force in B [m/s^2]; +g on z at rest
``altitude``       (1,)       barometric altitude above the take-off ground [m]
``velocity``       (3,)       visual-odometry velocity ``v_B`` in B [m/s], the last valid one
``velocity_valid`` (1,)       1 on a step with a fresh valid estimate, else 0
``depth``          (H, W)     z-depth image [m], 0 where there is no return
``detection``      (7,)       ``DETECTION_FIELDS`` in the detector image (pixels)
``command``        (4,)       ``COMMAND_FIELDS``: the task's set-points
=================  =========  ===========================================================
"""

from __future__ import annotations

OBSERVATION_KEYS = (
    "attitude",
    "gyro",
    "accel",
    "altitude",
    "velocity",
    "velocity_valid",
    "depth",
    "detection",
    "command",
)

#: Layout of ``observation["detection"]``: box centre (u, v) and size (w, h) in pixels of
#: the detector image, z-depth of the target centre [m]; all zeros when ``valid`` is 0.
DETECTION_FIELDS = ("valid", "confidence", "u", "v", "w", "h", "depth")

#: Layout of ``observation["command"]``: loiter altitude [m] and speed [m/s], tracking
#: horizontal standoff ``d_xy`` [m] and vertical offset ``d_z`` [m] (paper symbols).
COMMAND_FIELDS = ("altitude", "speed", "standoff_xy", "standoff_z")

#: Detector image size (width, height) [px], the paper's 320 x 240 stream.
DETECTOR_IMAGE_SIZE = (320, 240)
