"""RSSM parts (eq. (3)): shapes over leading batch dims, categorical sampling, TorchRL parity."""
import pytest
import torch
from torchrl.modules.models.model_based import RSSMPriorV3

from deformnet_rl.modules import (
    CategoricalRSSMPrior,
    EmbeddingPredictor,
    GoalConditionedRewardPredictor,
    RSSMPosteriorV3,
)

NC, NK, BELIEF, A = 4, 5, 8, 3


def _prior(unimix=0.0):
    return CategoricalRSSMPrior(action_dim=A, hidden_dim=16, belief_dim=BELIEF, num_categoricals=NC,
                                num_classes=NK, unimix=unimix)


def test_prior_accepts_three_leading_batch_dims_and_matches_flat_call():
    prior = _prior()
    state = torch.nn.functional.one_hot(torch.randint(NK, (2, 3, 4, NC)), NK).float().flatten(-2)
    belief = torch.randn(2, 3, 4, BELIEF)
    action = torch.randn(2, 3, 4, A)
    logits, next_state, next_belief = prior(state, belief, action)
    assert logits.shape == (2, 3, 4, NC, NK)
    assert next_state.shape == (2, 3, 4, NC * NK)
    flat_logits, _, flat_belief = prior(state.reshape(-1, NC * NK), belief.reshape(-1, BELIEF), action.reshape(-1, A))
    torch.testing.assert_close(next_belief.reshape(-1, BELIEF), flat_belief)
    torch.testing.assert_close(logits.reshape(-1, NC, NK), flat_logits)


def test_prior_has_the_parameters_of_torchrl_rssm_prior_v3():
    ours = _prior()
    theirs = RSSMPriorV3(action_shape=(A,), action_dim=A, hidden_dim=16, rnn_hidden_dim=BELIEF,
                         num_categoricals=NC, num_classes=NK)
    theirs.load_state_dict(ours.state_dict())
    state, belief, action = torch.zeros(6, NC * NK), torch.randn(6, BELIEF), torch.randn(6, A)
    torch.testing.assert_close(ours(state, belief, action)[0], theirs(state, belief, action)[0])


def test_prior_state_is_one_hot_per_categorical_with_straight_through_gradient():
    prior = _prior()
    action = torch.randn(7, A, requires_grad=True)
    _, state, _ = prior(torch.zeros(7, NC * NK), torch.zeros(7, BELIEF), action)
    per_cat = state.reshape(7, NC, NK)
    assert torch.equal(per_cat.detach().sum(-1), torch.ones(7, NC))
    assert set(per_cat.detach().unique().tolist()) <= {0.0, 1.0}
    (state * torch.randn_like(state)).sum().backward()
    assert action.grad is not None and action.grad.abs().sum() > 0


def test_unimix_makes_every_class_reachable_from_a_peaked_prior():
    prior = _prior(unimix=0.5)
    last = prior.rnn_to_prior_projector[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([50.0] + [0.0] * (NK - 1)).repeat(NC))
    _, state, _ = prior(torch.zeros(4000, NC * NK), torch.zeros(4000, BELIEF), torch.zeros(4000, A))
    freq = state.reshape(4000, NC, NK).mean((0, 1))
    # mix 0.5: class 0 gets 0.5 + 0.5/5 = 0.6, the others 0.1 each.
    torch.testing.assert_close(freq, torch.tensor([0.6, 0.1, 0.1, 0.1, 0.1]), atol=0.03, rtol=0)


def test_prior_rejects_non_positive_action_dim():
    with pytest.raises(ValueError, match="action_dim"):
        CategoricalRSSMPrior(action_dim=0)


def test_posterior_and_predictors_keep_leading_dims():
    posterior = RSSMPosteriorV3(hidden_dim=16, num_categoricals=NC, num_classes=NK, rnn_hidden_dim=BELIEF,
                                obs_embed_dim=6)
    logits, state = posterior(torch.randn(2, 5, BELIEF), torch.randn(2, 5, 6))
    assert logits.shape == (2, 5, NC, NK) and state.shape == (2, 5, NC * NK)
    emb = EmbeddingPredictor(BELIEF, NC * NK, 6, hidden_dim=16)(torch.randn(2, 5, BELIEF), state)
    assert emb.shape == (2, 5, 6)
    reward = GoalConditionedRewardPredictor(BELIEF, NC * NK, 6, hidden_dim=16)(
        torch.randn(2, 5, BELIEF), state, torch.randn(2, 5, 6))
    assert reward.shape == (2, 5, 1)


def test_reward_predictor_depends_on_the_goal_embedding():
    head = GoalConditionedRewardPredictor(BELIEF, NC * NK, 6, hidden_dim=16)
    belief, state = torch.randn(3, BELIEF), torch.rand(3, NC * NK)
    assert not torch.allclose(head(belief, state, torch.zeros(3, 6)), head(belief, state, torch.ones(3, 6)))
