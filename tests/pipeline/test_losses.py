"""The loss-embedding study of ``jaxell.pipeline.losses`` against known answers."""

import pytest

from jaxell.pipeline import gradient_stats


def test_gradient_stats_are_the_median_and_max_of_the_step_norms():
    # Medians by hand: (2 + 3) / 2 and (4 + 4) / 2; the largest weight norm is twice it.
    got = gradient_stats([3.0, 1.0, 10.0, 2.0], [4.0, 2.0, 8.0, 4.0])
    assert got == {
        "out_grad_median": 2.5,
        "out_grad_max": 10.0,
        "weight_grad_median": 4.0,
        "weight_grad_max_over_median": 2.0,
    }
    assert all(type(v) is float for v in got.values())  # JSON-ready, not numpy scalars
    assert gradient_stats([7.0], [0.5]) == pytest.approx(
        {"out_grad_median": 7.0, "out_grad_max": 7.0, "weight_grad_median": 0.5,
         "weight_grad_max_over_median": 1.0}
    )  # fmt: skip


def test_gradient_stats_of_a_run_without_recorded_steps_is_empty():
    assert gradient_stats([], []) == {}
