"""Pose metrics on cases with known answers."""

import jax.numpy as jnp
import numpy as np
import pytest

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


# ----------------------------------------------------------------------------- intervals


def test_bootstrap_interval_of_a_mean_matches_the_normal_theory():
    from jaxell.metrics import bootstrap, interval

    x = np.random.default_rng(0).normal(size=400)
    rep = bootstrap(x)
    iv = interval(rep, x.mean())
    half = 1.96 * x.std() / np.sqrt(len(x))  # the textbook 95 % half-width
    assert iv["lo"] < x.mean() < iv["hi"]
    np.testing.assert_allclose(iv["hi"] - iv["lo"], 2 * half, rtol=0.1)
    np.testing.assert_allclose(0.5 * (iv["hi"] + iv["lo"]), x.mean(), atol=0.1 * half)


def test_bootstrap_resamples_seeds_and_frames_paired():
    from jaxell.metrics import bootstrap, within_noise

    # Constant per seed: only the seed stage varies the replicates, over the seeds' values.
    per_seed = np.array([[0.0] * 5, [1.0] * 5, [2.0] * 5])
    rep = bootstrap(per_seed, n=500)
    assert set(np.unique(np.round(rep * 3)).tolist()) <= set(range(7))  # means of 3 draws
    assert rep.min() >= 0.0 and rep.max() <= 2.0 and rep.std() > 0.2
    # The same frames in every replicate for tables with the same frame count: a method and a
    # copy of it shifted by 0.1 differ by exactly 0.1 in every replicate (a paired bootstrap),
    # whatever their seed counts.
    c = np.random.default_rng(1).normal(size=50)
    a, b = np.repeat(c[None] - 0.1, 3, axis=0), c  # three identical seeds; one seed
    diff = bootstrap(b) - bootstrap(a)
    np.testing.assert_allclose(diff, 0.1, atol=1e-12)
    assert not within_noise({"lo": 0.05, "hi": 0.2}) and within_noise({"lo": -0.1, "hi": 0.2})
    med = bootstrap(np.arange(11.0), lambda x: np.median(x, axis=1), n=200)
    assert med.min() >= 0 and med.max() <= 10 and np.all(med == np.round(med))
    with pytest.raises(ValueError, match="values"):
        bootstrap(np.zeros((2, 0)))


def test_position_frames_reproduce_the_table():
    from jaxell.metrics import PositionResult, position_frames, summarise_positions

    rng = np.random.default_rng(2)
    n = 37
    r = PositionResult(rng.uniform(0, 0.2, n), rng.uniform(0, 25, n), rng.uniform(0, 0.05, n),
                       rng.uniform(0.5, 1, n), np.ones(n, bool))  # fmt: skip
    r.position_error[3] = np.inf
    table = summarise_positions(r, 0.2)
    for k, (v, stat) in position_frames(r, 0.2).items():
        assert (np.median(v) if stat == "median" else np.mean(v)) == pytest.approx(table[k])


def test_paired_difference_matches_the_paired_normal_theory_and_words():
    from jaxell.metrics import interval_scope, paired_difference, strict, verdict, with_interval

    rng = np.random.default_rng(3)
    c = rng.normal(size=300)
    a, b = c + 0.3 + 0.2 * rng.normal(size=300), c  # paired: a shared per-frame part
    ia, ib = with_interval(a), with_interval(b)
    assert ia[0]["lo"] <= ia[0]["mean"] <= ia[0]["hi"]
    assert ia[0]["mean"] == pytest.approx(a.mean())
    d = paired_difference(ia, ib)
    assert d["mean"] == pytest.approx(a.mean() - b.mean())
    # Independent truth: the textbook paired interval, mean(a − b) ± 1.96 sd(a − b) / √N,
    # far narrower than the unpaired one (the shared part cancels).
    half = 1.96 * np.std(a - b) / np.sqrt(len(a))
    np.testing.assert_allclose(d["hi"] - d["lo"], 2 * half, rtol=0.1)
    assert verdict("x", d, "a", "b") == (
        f"x {d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]: a better"
    )
    assert verdict("x", d, "a", "b", higher_is_better=False).endswith(": b better")
    tie = paired_difference(with_interval(c + 0.01 * rng.normal(size=300)), ib)
    assert tie["lo"] <= 0 <= tie["hi"] and verdict("x", tie, "a", "b").endswith(
        "tie (within noise)"
    )
    # Medians: over S seeds × N frames; two medians infinite in some replicate have no interval.
    m, _ = with_interval(np.array([[1.0, 2, 3], [4, 5, 6]]), "median", seed=1)
    assert m["mean"] == 3.5 and m["lo"] <= 3.5 <= m["hi"]
    inf = np.array([np.inf, np.inf, 1.0])
    assert paired_difference(with_interval(inf, "median"), with_interval(inf, "median")) is None
    assert verdict("x", None, "a", "b") == "x: no interval (a median is infinite)"
    assert strict({"mean": 1.0, "lo": 0.5, "hi": np.inf}) == {"mean": 1.0, "lo": 0.5, "hi": None}
    assert interval_scope(1) == "test frames (one training seed)"
    assert interval_scope(3, "test crops") == "training seeds × test crops"
    with pytest.raises(ValueError, match="statistic"):
        with_interval(c, "mode")
