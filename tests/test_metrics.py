"""Pose metrics on cases with known answers."""

import jax.numpy as jnp
import numpy as np

from jaxell.metrics import add, adds, position_error, proj_2d, rotation_error_deg


def rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def test_rotation_error_known_angles_including_0_and_180():
    for deg in (0.0, 1e-7, 1.0, 45.0, 90.0, 179.9999, 180.0):
        got = float(rotation_error_deg(jnp.asarray(rot_z(deg)), jnp.eye(3)))
        assert abs(got - deg) < 1e-6, (deg, got)
    # Symmetric and invariant to a common rotation.
    A, B, C = rot_z(10.0), rot_z(-25.0), np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    np.testing.assert_allclose(rotation_error_deg(A, B), 35.0)
    np.testing.assert_allclose(rotation_error_deg(A @ C, B @ C), 35.0)
    assert (
        rotation_error_deg(jnp.asarray(A, jnp.float32), jnp.asarray(B, jnp.float32)).dtype
        == jnp.float32
    )


def test_position_error_is_distance_between_camera_centres():
    R = rot_z(30.0)
    C1, C2 = np.array([1.0, 2.0, 3.0]), np.array([1.0, 2.0, 5.0])
    np.testing.assert_allclose(position_error(R, -R @ C1, np.eye(3), -C2), 2.0)


def test_add_adds_proj2d_known_answers():
    pts = np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.1, 0], [0, -0.1, 0]])
    R, t = np.eye(3), np.array([0.0, 0, 1.0])
    # A 1 cm shift: ADD = 1 cm; ADD-S ≤ ADD.
    np.testing.assert_allclose(add(R, t + [0.01, 0, 0], R, t, pts), 0.01)
    # A 180° turn about z maps this symmetric model onto itself: ADD-S 0, ADD = 0.2 m.
    np.testing.assert_allclose(adds(rot_z(180.0), t, R, t, pts), 0.0, atol=1e-12)
    np.testing.assert_allclose(add(rot_z(180.0), t, R, t, pts), 0.2)
    # 2D projection: a 1 cm shift at 1 m with f = 500 px moves every point by 5 px.
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    np.testing.assert_allclose(proj_2d(R, t + [0.01, 0, 0], R, t, K, pts), 5.0)
    # Batched.
    Rb = np.broadcast_to(R, (3, 3, 3))
    tb = np.broadcast_to(t, (3, 3))
    assert add(Rb, tb, Rb, tb, np.broadcast_to(pts, (3, 4, 3))).shape == (3,)
