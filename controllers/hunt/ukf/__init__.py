"""Unscented Kalman filters of the HUNT expert on the instantaneous relative frame R_t.

Both filters keep the paper's state (Methodology, Loitering/Tracking State Estimation)

    x = [p_RB (3), v_RB (3), q_RB (4), b_p (1), b_a (3), b_g (3)]          (17 numbers)

with a 16-dimensional error state ``dx = [dp, dv, dtheta, db_p, db_a, db_g]``.  The attitude
error is a rotation vector in the *body* frame (right perturbation):
``q_true = q_hat * exp(dtheta)``.  Sigma points are generated on the manifold
(``x [+] dx``), propagated through the nonlinear model, and averaged on the manifold
(iterated weighted mean of rotation-vector deviations).  The unscented transform is the
standard scaled one (Merwe: alpha, beta, kappa), written here on numpy because filterpy is
unmaintained and has no manifold (quaternion) support.

Units: p [m], v [m/s], q unit quaternion scalar first (``hunt_env.frames`` convention:
q_RB rotates B-vectors into R), b_p [m], b_a [m/s^2], b_g [rad/s].

Frames (``docs/ARCHITECTURE.md``): B body (x forward, y left, z up); R gravity aligned, z up.

* :class:`LoiterUKF`: R_t anchored to gravity and the take-off heading, origin under the
  take-off point on the ground, so the state starts at ``p_RB = (0, 0, altitude)``.
  Propagated with accelerometer and gyroscope, updated with barometric altitude,
  visual-odometry velocity and the flight controller's attitude.
* :class:`TrackingUKF`: R_t re-anchored on the target every cycle (origin at the target,
  gravity aligned, axes shared with the loiter frame, so yaw is the flight controller's).
  Propagated with the gyroscope only, updated with the detection's target-relative position
  and the flight controller's attitude.  ``confidence()`` is the paper's ``tr(P_t)``.

Attitude as a measurement: the paper treats attitude as an instantaneous relative
observable (roll and pitch from gravity, yaw relative to the take-off heading), so the
flight controller's ``q_RB`` (observation ``attitude``) is fused as a direct measurement of
the attitude state in both filters.  Its yaw *defines* the yaw of R_t: its slow drift is a
drift of the frame, not an error the filter could or should remove.

Robustness: NaN/inf in any input is a dropout (that update is skipped and the call returns
``False``); ``predict``/``update_*`` never raise on bad sensor data; the covariance is kept
symmetric positive definite (symmetrised after every step, eigenvalue floor on failure of
the Cholesky factorisation, Joseph form for the linear updates).

The package: :mod:`~controllers.hunt.ukf.config` (state layout, :class:`UKFConfig`),
:mod:`~controllers.hunt.ukf.core` (batched quaternion maps, the shared manifold UKF),
:mod:`~controllers.hunt.ukf.loiter` and :mod:`~controllers.hunt.ukf.tracking` (the two filters).
"""

from controllers.hunt.ukf.config import ERROR_STATE_DIM, STATE_DIM, UKFConfig
from controllers.hunt.ukf.loiter import LoiterUKF
from controllers.hunt.ukf.tracking import TrackingUKF

__all__ = ["UKFConfig", "LoiterUKF", "TrackingUKF", "ERROR_STATE_DIM", "STATE_DIM"]
