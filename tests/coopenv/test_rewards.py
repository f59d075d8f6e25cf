import numpy as np
import pytest

from coopenv.rewards import Outcome, Reward, rewards


def test_reward_formula_and_team_mean():
    out = rewards(np.array([0.8, 0.5]), np.array([0.5, 0.5]), np.array([45_000, 0]), 90_000, np.array([1, 0]),
                  cost_weight=1.0)
    np.testing.assert_allclose(out, [0.8 - 0.5 - 0.5 - 0.1, 0.0])
    default = rewards(np.array([0.8, 0.5]), np.array([0.5, 0.5]), np.array([45_000, 0]), 90_000, np.array([1, 0]))
    np.testing.assert_allclose(default, [0.8 - 0.5 - 0.1, 0.0])  # the budget is the constraint, bytes are free
    team = rewards(np.array([0.8, 0.5]), np.array([0.5, 0.5]), np.array([45_000, 0]), 90_000, np.array([1, 0]),
                   cost_weight=1.0, team=True)
    np.testing.assert_allclose(team, [out.mean()] * 2)


def test_reward_terms_are_named_weighted_and_summed():
    outcome = Outcome(np.array([0.8, 0.5]), np.array([0.5, 0.5]), np.array([45_000, 0]), 90_000, np.array([1, 0]))
    total, terms = Reward(cost_weight=2.0, drop_penalty=0.3)(outcome)
    assert list(terms) == ["gain", "bytes", "dropped"]
    np.testing.assert_allclose(terms["gain"], [0.3, 0.0])
    np.testing.assert_allclose(terms["bytes"], [-1.0, 0.0])
    np.testing.assert_allclose(terms["dropped"], [-0.3, 0.0])
    np.testing.assert_allclose(total, sum(terms.values()))
    team, team_terms = Reward(team=True)(outcome)
    np.testing.assert_allclose(team, [rewards(*vars(outcome).values()).mean()] * 2)
    np.testing.assert_allclose(sum(team_terms.values()), team)


def test_a_subclass_adds_a_term():
    class WithBonus(Reward):
        def terms(self, outcome):
            return {**super().terms(outcome), "bonus": np.full(len(outcome.quality), 0.25)}

    outcome = Outcome(np.array([0.5]), np.array([0.5]), np.array([0]), 1000, np.array([0]))
    total, terms = WithBonus()(outcome)
    assert terms["bonus"][0] == 0.25 and total[0] == 0.25


@pytest.mark.parametrize("kwargs, message", [
    ({"cost_weight": float("nan")}, "cost_weight"), ({"cost_weight": -0.1}, "cost_weight"),
    ({"drop_penalty": float("inf")}, "drop_penalty"), ({"drop_penalty": "0.1"}, "drop_penalty"),
    ({"team": "False"}, "team_reward"),
])
def test_bad_reward_settings_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Reward(**kwargs)


def test_checked_refuses_rewards_and_terms_that_are_not_one_finite_number_per_agent():
    from coopenv.rewards import checked

    class Mine(Reward):
        pass

    outcome = Outcome(np.array([0.8, 0.5]), np.array([0.5, 0.5]), np.array([45_000, 0]), 90_000, np.array([1, 0]))
    result = Mine()(outcome)
    total, terms = checked(Mine(), result, 2)
    assert total is result[0] and terms is result[1]  # what a valid reward gave, unchanged
    np.testing.assert_array_equal(checked(Mine(), ([1, 2], {}), 2)[0], [1.0, 2.0])
    for bad, message in ((result, r"rewards of shape \(2,\); the step has 3 live agents"),
                         ((np.array([np.nan, 0.0]), {}), "rewards with NaN"),
                         ((np.zeros(2), {"x": np.array([0.0, -np.inf])}), "term 'x' with NaN or infinite"),
                         ((np.zeros(2), {"x": 1.0}), r"term 'x' of shape \(\)"),
                         ((np.array([1j, 0]), {}), "not numbers"),
                         ((np.zeros(2), None), "terms as a dict"),
                         (np.zeros(2), r"must return \(rewards, terms\)")):
        with pytest.raises(ValueError, match=f"^Mine .*{message}"):
            checked(Mine(), bad, 3 if bad is result else 2)
