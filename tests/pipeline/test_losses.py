"""The loss-embedding study of ``jaxell.pipeline.losses`` against known answers."""

import json

import numpy as np
import pytest

from jaxell.pipeline import (
    FORM_LABELS,
    PAPER_FORM_ORDER,
    cached_pair_study,
    gradient_stats,
    pair_losses,
    paper_ordering,
)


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


def _ranks(x):
    r = np.empty(len(x))
    r[np.argsort(x)] = np.arange(len(x))
    return r


def test_cached_pair_study_reuses_a_matching_file_and_reruns_otherwise(tmp_path):
    path = tmp_path / "pairs.json"
    # A planted file with the requested n and forms (in another order) is returned as it is.
    planted = {"n": 40, "seed": 0, "iou_mean": {"near": 0.5},
               "spearman": {"inv_ab2": {}, "ab": {"all": 9.0}}}  # fmt: skip
    path.write_text(json.dumps(planted))
    assert cached_pair_study(path, ["ab", "inv_ab2"], 40, 0) == planted
    # Another n, other forms, another seed, or a file without its seed: the study is run and
    # the file replaced by it.
    unseeded = {k: v for k, v in planted.items() if k != "seed"}
    for forms, n, seed, old in ((["ab", "inv_ab2"], 60, 0, planted), (["ab"], 40, 0, planted),
                                (["ab", "inv_ab2"], 40, 1, planted),
                                (["ab", "inv_ab2"], 40, 0, unseeded)):  # fmt: skip
        path.write_text(json.dumps(old))
        got = cached_pair_study(path, forms, n, seed)
        assert got["n"] == n and got["seed"] == seed and sorted(got["spearman"]) == sorted(forms)
        assert json.loads(path.read_text()) == got
        # Spearman ρ is the correlation of the ranks (no ties among continuous values).
        iou, losses, _ = pair_losses(["ab"], n, seed)
        want = np.corrcoef(_ranks(losses["ab"]), _ranks(iou))[0, 1]
        assert got["spearman"]["ab"]["all"] == pytest.approx(want, abs=1e-12)
    # No file: the study is run and written.
    fresh = tmp_path / "new" / "pairs.json"
    fresh.parent.mkdir()
    assert cached_pair_study(fresh, ["ab"], 40, 0) == json.loads(fresh.read_text())


def test_paper_ordering_ranks_the_papers_forms_by_mean_iou():
    # The paper's order (its Table): 1/α² worst, then 1/α, α², α best.
    assert PAPER_FORM_ORDER == ("inv_ab2", "inv_ab", "ab2", "ab")
    assert paper_ordering({"inv_ab2": 0.873, "inv_ab": 0.910, "ab2": 0.919, "ab": 0.921}) == (
        ["inv_ab2", "inv_ab", "ab2", "ab"],
        ["inv_ab2", "inv_ab", "ab2", "ab"],
    )
    # Forms outside the paper's four (distance) are left out; the others in their IoU order.
    got = paper_ordering({"ab": 0.9, "distance": 0.99, "inv_ab2": 0.95, "ab2": 0.8})
    assert got == (["inv_ab2", "ab2", "ab"], ["ab2", "ab", "inv_ab2"])
    # A tie keeps the paper's order, whatever the order of the mapping.
    assert paper_ordering({"ab": 0.5, "inv_ab": 0.5}) == (["inv_ab", "ab"], ["inv_ab", "ab"])
    assert paper_ordering({"distance": 0.7}) == ([], [])


def test_every_sampling_form_has_its_papers_name():
    from jaxell.nn.losses import SAMPLING_FORMS

    assert set(FORM_LABELS) == set(SAMPLING_FORMS)
    assert FORM_LABELS["ab"] == "diag(α, β)" and FORM_LABELS["inv_ab2"] == "diag(1/α², 1/β²)"
