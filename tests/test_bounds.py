"""Hand-computed checks of the HCG value-bound functions (Eqs. 3-6)."""
import math

import pytest
import torch

from torchrl_hcg.objectives.bounds import (
    augmented_distance,
    hcg_next_value,
    likelihood,
    lipschitz_bound,
)


class TestAugmentedDistance:
    def test_hand_computed_broadcast(self):
        # query s = (0, 0), g~ = (1,)
        s = torch.tensor([[0.0, 0.0]])
        g = torch.tensor([[1.0]])
        # neighbour 0: s' = (3, 4) -> ||s - s'|| = 5; g~' = (1,) -> 0;  d = 2 * 5 + 0 = 10
        # neighbour 1: s' = (0, 0) -> 0;               g~' = (-1,) -> 2; d = 2 * 0 + 2 = 2
        # neighbour 2: s' = (1, 0) -> 1;               g~' = (4,) -> 3;  d = 2 * 1 + 3 = 5
        nb_s = torch.tensor([[[3.0, 4.0], [0.0, 0.0], [1.0, 0.0]]])
        nb_g = torch.tensor([[[1.0], [-1.0], [4.0]]])
        d = augmented_distance(s, g, nb_s, nb_g, state_weight=2.0)
        assert d.shape == (1, 3)
        torch.testing.assert_close(d, torch.tensor([[10.0, 2.0, 5.0]]))

    def test_not_squared_sum_of_norms(self):
        # Eq. 3 adds the two norms: l=1, ||ds|| = 3, ||dg|| = 4 -> 7 (not sqrt(9 + 16) = 5)
        d = augmented_distance(
            torch.zeros(1, 1), torch.zeros(1, 1), torch.tensor([[3.0]]), torch.tensor([[4.0]]), 1.0
        )
        torch.testing.assert_close(d, torch.tensor([7.0]))

    def test_batch_of_two(self):
        s = torch.tensor([[0.0], [1.0]])
        g = torch.tensor([[0.0], [0.0]])
        nb_s = torch.tensor([[[1.0]], [[1.0]]])  # |0-1| = 1, |1-1| = 0
        nb_g = torch.tensor([[[2.0]], [[0.5]]])  # |0-2| = 2, |0-0.5| = 0.5
        # l = 0.5: row 0 -> 0.5 * 1 + 2 = 2.5 ; row 1 -> 0 + 0.5 = 0.5
        d = augmented_distance(s, g, nb_s, nb_g, 0.5)
        torch.testing.assert_close(d, torch.tensor([[2.5], [0.5]]))

    def test_bad_shapes_and_weight(self):
        with pytest.raises(ValueError, match="last"):
            augmented_distance(torch.zeros(1, 2), torch.zeros(1, 1), torch.zeros(1, 3, 3), torch.zeros(1, 3, 1), 1.0)
        with pytest.raises(ValueError, match="state_weight"):
            augmented_distance(torch.zeros(1, 2), torch.zeros(1, 1), torch.zeros(1, 3, 2), torch.zeros(1, 3, 1), -1.0)
        with pytest.raises(ValueError, match="leading"):
            augmented_distance(torch.zeros(1, 2), torch.zeros(1, 1), torch.zeros(1, 3, 2), torch.zeros(1, 2, 1), 1.0)


class TestLikelihood:
    def test_hand_computed(self):
        q_self = torch.tensor([-1.0, -2.0])
        q_nb = torch.tensor([[-1.5, -3.0, 10.0], [-2.25, -1.75, -2.0]])
        mask = torch.tensor([[True, True, False], [True, True, True]])
        # row 0: |-1 - -1.5| = 0.5, |-1 - -3| = 2 (third masked: |-1 - 10| = 11 ignored) -> max 2 -> F = 0.5
        # row 1: 0.25, 0.25, 0 -> max 0.25 -> F = 4
        F = likelihood(q_self, q_nb, mask)
        torch.testing.assert_close(F, torch.tensor([0.5, 4.0]))

    def test_no_neighbour_and_zero_difference_are_inf(self):
        q_self = torch.tensor([1.0, 1.0])
        q_nb = torch.tensor([[5.0, 5.0], [1.0, 1.0]])
        mask = torch.tensor([[False, False], [True, True]])
        # row 0: nothing valid -> +inf ; row 1: max diff 0 -> 1/0 = +inf
        F = likelihood(q_self, q_nb, mask)
        assert torch.isinf(F).all() and (F > 0).all()

    def test_zero_neighbour_slots(self):
        F = likelihood(torch.tensor([1.0]), torch.zeros(1, 0), torch.zeros(1, 0, dtype=torch.bool))
        assert torch.isinf(F).all()

    def test_mask_dtype(self):
        with pytest.raises(TypeError, match="mask"):
            likelihood(torch.zeros(1), torch.zeros(1, 2), torch.ones(1, 2))


class TestLipschitzBound:
    def test_hand_computed(self):
        q = torch.tensor([[-1.0, -0.5, 3.0], [-2.0, -4.0, 0.0]])
        d = torch.tensor([[0.2, 0.6, 0.1], [0.5, 0.1, math.inf]])
        mask = torch.tensor([[True, True, False], [True, True, False]])
        # L = 2
        # row 0: -1 - 0.4 = -1.4 ; -0.5 - 1.2 = -1.7 ; (masked: 3 - 0.2 = 2.8 ignored) -> -1.4
        # row 1: -2 - 1.0 = -3.0 ; -4 - 0.2 = -4.2 ; (masked, d = inf) -> -3.0
        b = lipschitz_bound(q, d, mask, lipschitz=2.0)
        torch.testing.assert_close(b, torch.tensor([-1.4, -3.0]))

    def test_no_valid_is_minus_inf(self):
        b = lipschitz_bound(torch.tensor([[1.0, 2.0]]), torch.tensor([[math.inf, math.inf]]),
                            torch.tensor([[False, False]]), lipschitz=0.0)
        # L = 0 and d = inf give 0 * inf = nan before masking: still -inf
        assert b.item() == -math.inf

    def test_bad_lipschitz(self):
        with pytest.raises(ValueError, match="lipschitz"):
            lipschitz_bound(torch.zeros(1, 1), torch.zeros(1, 1), torch.ones(1, 1, dtype=torch.bool), -0.1)


class TestHCGNextValue:
    def test_full_pipeline_hand_computed(self):
        # two queries, two neighbours each, l = 1, L = 1, eps2 = 1
        s = torch.tensor([[0.0], [0.0]])
        g = torch.tensor([[0.0], [0.0]])
        nb_s = torch.tensor([[[0.1], [0.3]], [[0.2], [0.0]]])
        nb_g = torch.tensor([[[0.0], [0.1]], [[0.0], [0.0]]])
        mask = torch.tensor([[True, True], [True, False]])
        # d row 0: 0.1 + 0 = 0.1 ; 0.3 + 0.1 = 0.4 ; row 1: 0.2 ; (masked)
        d = augmented_distance(s, g, nb_s, nb_g, 1.0)
        torch.testing.assert_close(d, torch.tensor([[0.1, 0.4], [0.2, 0.0]]))
        q_policy = torch.tensor([-1.0, -1.0])
        q_nb_policy = torch.tensor([[-3.0, -1.5], [-1.2, 7.0]])
        # F row 0: max(|-1 - -3|, |-1 - -1.5|) = 2 -> 0.5 (<= eps2: unfamiliar)
        # F row 1: |-1 - -1.2| = 0.2 -> 5 (> eps2: familiar)
        F = likelihood(q_policy, q_nb_policy, mask)
        torch.testing.assert_close(F, torch.tensor([0.5, 5.0]))
        q_nb_actions = torch.tensor([[-2.0, -1.8], [-5.0, 0.0]])
        # bound row 0: max(-2 - 0.1, -1.8 - 0.4) = max(-2.1, -2.2) = -2.1 ; row 1: -5 - 0.2 = -5.2
        bound = lipschitz_bound(q_nb_actions, d, mask, lipschitz=1.0)
        torch.testing.assert_close(bound, torch.tensor([-2.1, -5.2]))
        value, replaced = hcg_next_value(q_policy, F, bound, mask.any(-1), eps2=1.0)
        # row 0 unfamiliar -> bound -2.1 ; row 1 familiar -> q_policy -1
        torch.testing.assert_close(value, torch.tensor([-2.1, -1.0]))
        assert replaced.tolist() == [True, False]

    def test_no_neighbours_keeps_policy_value(self):
        mask = torch.zeros(3, 4, dtype=torch.bool)
        q_policy = torch.tensor([-1.0, -2.0, -3.0])
        F = likelihood(q_policy, torch.randn(3, 4), mask)  # +inf
        bound = lipschitz_bound(torch.randn(3, 4), torch.full((3, 4), math.inf), mask, 1.0)  # -inf
        # even with an enormous eps2, no neighbours -> q_policy
        value, replaced = hcg_next_value(q_policy, torch.zeros(3), bound, mask.any(-1), eps2=1e9)
        torch.testing.assert_close(value, q_policy)
        assert not replaced.any()
        value, replaced = hcg_next_value(q_policy, F, bound, mask.any(-1), eps2=1.0)
        torch.testing.assert_close(value, q_policy)
        assert not replaced.any()

    def test_all_familiar(self):
        q_policy = torch.tensor([-1.0, -0.5, -4.0])
        F = torch.tensor([2.0, 10.0, math.inf])  # all > eps2 = 1.5
        bound = torch.tensor([-9.0, -9.0, -9.0])
        value, replaced = hcg_next_value(q_policy, F, bound, torch.ones(3, dtype=torch.bool), eps2=1.5)
        torch.testing.assert_close(value, q_policy)
        assert not replaced.any()

    def test_threshold_is_strict(self):
        # Eq. 6 keeps Q only where F > eps2: F == eps2 uses the bound
        value, replaced = hcg_next_value(torch.tensor([0.0]), torch.tensor([1.0]), torch.tensor([-3.0]),
                                         torch.tensor([True]), eps2=1.0)
        assert value.item() == -3.0 and replaced.item()

    def test_shape_errors(self):
        with pytest.raises(ValueError, match="bound"):
            hcg_next_value(torch.zeros(2), torch.zeros(2), torch.zeros(3), torch.ones(2, dtype=torch.bool), 1.0)
        with pytest.raises(TypeError, match="has_neighbours"):
            hcg_next_value(torch.zeros(2), torch.zeros(2), torch.zeros(2), torch.ones(2), 1.0)


def test_lipschitz_violation_and_unfamiliar_by_hand():
    from torchrl_hcg.objectives.bounds import lipschitz_violation, unfamiliar

    q = torch.tensor([0.0, 0.0, 0.0])
    q_nb = torch.tensor([[-3.0, -0.5], [-1.0, 9.0], [5.0, 5.0]])
    dist = torch.tensor([[1.0, 0.1], [1.0, 0.0], [0.0, 0.0]])
    mask = torch.tensor([[True, True], [True, False], [False, False]])
    # row 0: max(3 - 2*1, 0.5 - 2*0.1) = max(1, 0.3) = 1; row 1: 1 - 2 = -1 (slot 2 invalid); row 2: none
    viol = lipschitz_violation(q, q_nb, dist, mask, lipschitz=2.0)
    assert viol.tolist() == [pytest.approx(1.0), -1.0, float("-inf")]
    F = torch.tensor([1 / 3, 1.0, float("inf")])
    n = mask.sum(-1)
    assert unfamiliar(F, viol, n, rule="lipschitz").tolist() == [True, False, False]
    assert unfamiliar(F, viol, n, rule="threshold", eps2=1.0).tolist() == [True, True, False]
    assert unfamiliar(F, viol, n, rule="threshold", eps2=1.0, min_neighbours=2).tolist() == [True, False, False]
    with pytest.raises(ValueError, match="familiarity must be one of"):
        unfamiliar(F, viol, n, rule="eq5")
