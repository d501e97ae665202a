import math

import numpy as np

from hunt_env.frames import (
    quat_conjugate,
    quat_from_euler,
    quat_from_yaw,
    quat_integrate,
    quat_multiply,
    quat_rotate,
    quat_to_euler,
    quat_to_rotmat,
    rotmat_to_quat,
    wrap_angle,
)


def test_yaw_quaternion_matches_paper_form():
    psi = 0.7
    assert np.allclose(quat_from_yaw(psi), [math.cos(psi / 2), 0, 0, math.sin(psi / 2)])
    assert np.allclose(quat_rotate(quat_from_yaw(math.pi / 2), [1, 0, 0]), [0, 1, 0], atol=1e-12)


def test_euler_round_trip_and_matrix_agree():
    rng = np.random.default_rng(0)
    for _ in range(50):
        r, p, y = rng.uniform(-1.2, 1.2, 3)
        q = quat_from_euler(r, p, y)
        assert np.allclose(quat_to_euler(q), (r, p, y), atol=1e-9)
        v = rng.normal(size=3)
        assert np.allclose(quat_to_rotmat(q) @ v, quat_rotate(q, v), atol=1e-12)
        q2 = rotmat_to_quat(quat_to_rotmat(q))
        assert min(np.linalg.norm(q2 - q), np.linalg.norm(q2 + q)) < 1e-9


def test_composition_and_inverse():
    a, b = quat_from_euler(0.1, -0.2, 0.3), quat_from_euler(-0.4, 0.2, 1.0)
    assert np.allclose(quat_to_rotmat(quat_multiply(a, b)), quat_to_rotmat(a) @ quat_to_rotmat(b))
    assert np.allclose(quat_multiply(a, quat_conjugate(a)), [1, 0, 0, 0])


def test_positive_pitch_is_nose_down_and_integration():
    q = quat_from_euler(0.0, 0.3, 0.0)
    x_axis = quat_rotate(q, [1, 0, 0])
    assert x_axis[2] < -0.29
    q = np.array([1.0, 0, 0, 0])
    for _ in range(100):
        q = quat_integrate(q, [0, 0, 1.0], 0.01)  # 1 rad about z
    assert math.isclose(quat_to_euler(q)[2], 1.0, abs_tol=1e-9)
    assert math.isclose(float(wrap_angle(3 * math.pi)), -math.pi, abs_tol=1e-12)


def test_rotation_matrix_of_float64_float32_and_lists_agree_with_the_formula():
    """The float64 fast path computes the documented matrix with the same IEEE operations
    as numpy's scalars; float32 input keeps float32 arithmetic."""
    rng = np.random.default_rng(4)
    for _ in range(100):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = (np.float64(c) for c in q)
        expected = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        assert np.array_equal(quat_to_rotmat(q), expected)
        assert np.array_equal(quat_to_rotmat(list(q)), expected)
        assert quat_to_rotmat(q.astype(np.float32)).dtype == np.float32
