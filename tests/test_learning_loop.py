"""The learners' loop: the hand-written PPO gradients are autograd's, the env's array form
is its dict form, the discriminator's dropout is dropout."""

import numpy as np
import pytest
import torch

from learning.nets import ActorCritic, Dropout, mlp, tanh_linears
from learning.ppo import _ppo_terms, ppo_gradients
from physical.perception import Perception
from learning.vec_env import VecEnv, WorldPool, train_seeds

from tests.model_fixtures import paper


@pytest.mark.parametrize("hidden", [(128, 64), (32,), (16, 16, 8)])
def test_ppo_gradients_are_autograds(hidden):
    torch.manual_seed(0)
    model = ActorCritic(20, 5, hidden).double()
    B = 96
    obs = torch.randn(B, 20, dtype=torch.float64)
    mask = torch.rand(B, 5) > 0.4
    mask[:, 0] = True
    actions = torch.tensor([int(torch.nonzero(mask[i])[i % int(mask[i].sum())]) for i in range(B)])
    with torch.no_grad():
        logp, _, _ = model.evaluate(obs, mask, actions)
    old = logp + 0.4 * torch.randn(B, dtype=torch.float64)  # many ratios outside the clip range
    adv, ret = torch.randn(B, dtype=torch.float64), torch.randn(B, dtype=torch.float64)
    new_logp, entropy, value = model.evaluate(obs, mask, actions)
    loss, parts = _ppo_terms(new_logp, old, adv, value, ret, entropy, 0.2, 0.5, 0.05)
    model.zero_grad()
    loss.backward()
    want = [p.grad.clone() for p in model.parameters()]
    assert 0.2 < parts[3] < 0.8  # clipped and unclipped terms both present
    got_parts = ppo_gradients(model, obs, mask, actions, old, adv, ret, 0.2, 0.5, 0.05)
    for w, p in zip(want, model.parameters()):
        torch.testing.assert_close(p.grad, w, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(got_parts, parts, rtol=1e-12, atol=1e-14)


def test_tanh_linears_recognises_only_tanh_mlps():
    assert len(tanh_linears(mlp(4, (8, 8), 2))) == 3
    assert tanh_linears(mlp(4, (8,), 2, act=torch.nn.ReLU)) is None
    assert tanh_linears(mlp(4, (8,), 2, dropout=0.1)) is None
    assert tanh_linears(torch.nn.Linear(4, 2)) is None


@pytest.mark.parametrize("perception", [None, "delayed"])
def test_advance_is_step_without_the_dict(perception):
    sc = paper()
    per = None if perception is None else Perception.delayed(sc)
    envs = [VecEnv(WorldPool(sc, train_seeds(sc, 16), per, sc.intent.weights), 64, seed=5) for _ in range(2)]
    for env in envs:
        env.reset()
    rng = np.random.default_rng(0)
    for _ in range(12):
        a = np.where(envs[0].mask, rng.random(envs[0].mask.shape), -1.0).argmax(axis=1)
        a[rng.random(64) < 0.1] = 3  # some masked actions: overridden
        obs, mask, reward, done, info = envs[0].step(a)
        r2, d2, util, length, over = envs[1].advance(a)
        np.testing.assert_array_equal(envs[1].obs, obs)
        np.testing.assert_array_equal(envs[1].mask, mask)
        np.testing.assert_array_equal(r2, reward)
        np.testing.assert_array_equal(d2, done)
        np.testing.assert_array_equal(util, info["utility"])
        np.testing.assert_array_equal(length, info["length"])
        np.testing.assert_array_equal(over, info["overridden"])


def test_dropout_keeps_one_minus_p_scaled_and_is_off_in_eval():
    torch.manual_seed(0)
    d = Dropout(0.3)
    x = torch.ones(400, 500)
    y = d(x)
    kept = y != 0
    assert abs(kept.float().mean().item() - 0.7) < 0.005
    torch.testing.assert_close(y[kept], torch.full((int(kept.sum()),), 1 / 0.7))
    d.eval()
    assert torch.equal(d(x), x)


def _permute_clusters(obs, C, perm):
    """The observation of the same state with the clusters renumbered: new cluster i is old perm[i]."""
    from physical.observation import GLOBAL, PER_CLUSTER, PER_PAIR, PER_PAIR_NEXT

    N = obs.shape[0]
    glob, o = obs[:, :GLOBAL], GLOBAL
    loc = obs[:, o:o + C + 1]
    o += C + 1
    per = obs[:, o:o + PER_CLUSTER * C].reshape(N, C, PER_CLUSTER)
    o += PER_CLUSTER * C
    two = obs[:, o:o + PER_PAIR * C * C].reshape(N, C, PER_PAIR, C)
    nxt = obs[:, o + PER_PAIR * C * C:].reshape(N, C, C, PER_PAIR_NEXT)
    loc = torch.cat([loc[:, :1], loc[:, 1:][:, perm]], dim=1)
    return torch.cat([glob, loc, per[:, perm].reshape(N, -1), two[:, perm][:, :, :, perm].reshape(N, -1),
                      nxt[:, perm][:, :, perm].reshape(N, -1)], dim=1)


def test_cluster_sets_are_permutation_equivariant_for_any_cluster_count():
    from physical.observation import obs_dim

    torch.manual_seed(0)
    model = ActorCritic(obs_dim(4), 5, (16,), arch="sets").double()
    for C in (2, 4, 7):
        obs = torch.randn(6, obs_dim(C), dtype=torch.float64)
        mask = torch.ones(6, C + 1, dtype=torch.bool)
        perm = torch.randperm(C)
        logits, value = model.logits(obs, mask), model.value(obs)
        moved = _permute_clusters(obs, C, perm)
        torch.testing.assert_close(model.logits(moved, mask), torch.cat([logits[:, :1], logits[:, 1:][:, perm]], 1))
        torch.testing.assert_close(model.value(moved), value)
