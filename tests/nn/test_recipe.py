"""The one training recipe of jaxell (``jaxell.nn.train.training_config``,
``validation_split``), against its definition."""

import numpy as np
import pytest

from jaxell.nn.train import TRAIN_PRESETS, training_config, validation_split


def test_training_config_moves_the_lr_halvings_in_proportion():
    cpu, paper = TRAIN_PRESETS["cpu"], TRAIN_PRESETS["paper"]
    assert cpu.lr_decay == "cosine" and cpu.lr_halve_at is None
    assert training_config("cpu") == cpu
    c = training_config("cpu", epochs=60, seed=3, batch_size=8)
    assert c.lr_halve_at is None and c.epochs == 60 and c.seed == 3 and c.batch_size == 8
    assert paper.epochs == 100 and paper.lr_halve_at == 50
    assert training_config("paper", epochs=10).lr_halve_at == (5,)
    assert training_config("paper", epochs=1).lr_halve_at == (1,)
    # Rounded, at least 1, repeats merged; periods capped at the epochs.
    c = training_config("cpu", epochs=2)
    assert c.eval_every == 2 and c.checkpoint_every == 2
    m = training_config("cpu", model={"head": "multibin"}, masking="mask")
    assert m.model.head == "multibin" and m.masking == "mask" and m.model.depth == cpu.model.depth
    # The log-area term (tried, not in a preset) is the sampling head's.
    assert cpu.area_weight == 0.0 and training_config("cpu", area_weight=5.0).area_weight == 5.0
    with pytest.raises(ValueError, match="area_weight"):
        training_config("cpu", model={"head": "multibin"}, area_weight=1.0)
    for kwargs, name in (({"preset": "gpu"}, "preset"), ({"epochs": 0}, "epochs"),
                         ({"colour": 1}, "colour")):  # fmt: skip
        with pytest.raises(ValueError, match=name):
            training_config(**kwargs)


@pytest.mark.parametrize("n", [2, 3, 5, 8, 23, 24, 100])
def test_validation_split_is_a_seeded_sixth(n):
    fit, val = validation_split(n, [0, 7])
    assert len(val) == max(min(4, n // 2), n // 6) and len(fit) == n - len(val)
    assert sorted(np.concatenate([fit, val]).tolist()) == list(range(n))
    np.testing.assert_array_equal(validation_split(n, [0, 7])[1], val)
    want = np.sort(np.random.default_rng([0, 7]).permutation(n)[: len(val)])
    np.testing.assert_array_equal(val, want)


def test_validation_split_rejects_too_few():
    with pytest.raises(ValueError, match="n must be"):
        validation_split(1, 0)


def test_config_json_round_trip_compares_equal():
    """A run's saved configuration, read back, equals the live one's ``to_json`` (the record
    check of ``pipeline.train_networks`` compares them: with tuples on one side and lists on
    the other no finished network was ever reused), and ``from_json`` restores the config."""
    import json

    from jaxell.nn.train import TRAIN_PRESETS, TrainConfig

    for cfg in TRAIN_PRESETS.values():
        saved = json.loads(json.dumps(cfg.to_json()))
        assert saved == cfg.to_json()
        assert TrainConfig.from_json(saved) == cfg
