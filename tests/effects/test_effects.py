import numpy as np
import pytest

from gapl.effects.functions import aggregate_effects, step_effects


def test_step_effects_known_answer():
    g = step_effects(reward=0.5, crashed=False, acceleration=3.0, steering=0.4, prev_acceleration=1.0)
    np.testing.assert_allclose(g, [0.5, 0.0, 9.0 + 0.16, 4.0])


def test_crash_step_uses_previous_command():
    # highway-env sets acceleration = -speed on a crash; that artefact must not count as effort
    g = step_effects(reward=0.0, crashed=True, acceleration=-25.0, steering=0.3, prev_acceleration=2.0,
                     prev_steering=0.1)
    np.testing.assert_allclose(g, [0.0, 1.0, 4.0 + 0.01, 0.0])


def test_aggregation_hand_computed():
    steps = [[1.0, 0.0, 1.0, 0.5], [2.0, 0.5, 4.0, 0.25], [3.0, 0.5, 0.0, 1.0]]
    o = aggregate_effects(steps, gamma=0.5)
    # R = 1 + 0.5*2 + 0.25*3 = 2.75 ; P = 1 - (1)(0.5)(0.5) = 0.75 ; E = 5 ; C = 1.75
    np.testing.assert_allclose(o, [2.75, 0.75, 5.0, 1.75])


def test_aggregation_crash_indicator_is_any_crash():
    o = aggregate_effects([[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]], gamma=1.0)
    assert o[1] == 1.0
    assert aggregate_effects([[0, 0, 0, 0]] * 4, gamma=1.0)[1] == 0.0


def test_aggregation_gamma_one_is_plain_sum():
    rng = np.random.default_rng(0)
    steps = rng.uniform(size=(10, 4))
    steps[:, 1] = 0
    o = aggregate_effects(steps, gamma=1.0)
    np.testing.assert_allclose(o[[0, 2, 3]], steps[:, [0, 2, 3]].sum(0))


@pytest.mark.parametrize("gamma", [0.0, -0.1, 1.5])
def test_bad_gamma(gamma):
    with pytest.raises(ValueError, match="gamma"):
        aggregate_effects([[0, 0, 0, 0]], gamma=gamma)
