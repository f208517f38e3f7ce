"""The vectorized core and its PettingZoo / Gymnasium views."""

import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

from physical.core import utility_of
from physical.policies import greedy, rollout
from learning.env import DBSGymEnv, DBSParallelEnv
from physical.perception import Perception
from learning.vec_env import VecEnv, WorldPool, demo_seeds, eval_seeds, train_seeds

from tests.model_fixtures import paper


@pytest.fixture(scope="module")
def sc():
    return paper()


@pytest.fixture(scope="module")
def twin():
    return paper(role="twin")


def test_parallel_api(sc):
    parallel_api_test(DBSParallelEnv(sc, weights=sc.intent.weights), num_cycles=200)
    parallel_api_test(DBSParallelEnv(sc, weights=sc.intent.weights, n_agents=3, seeds=range(20)), num_cycles=200)


def test_parallel_seed(sc):
    parallel_seed_test(lambda: DBSParallelEnv(sc, weights=sc.intent.weights), num_cycles=100)
    parallel_seed_test(lambda: DBSParallelEnv(sc, seeds=range(50), n_agents=2), num_cycles=100)


def test_gymnasium_check_env(sc, twin):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # render-mode notice: the env has no renderer
        check_env(DBSGymEnv(sc, weights=sc.intent.weights), skip_render_check=True)
        check_env(DBSGymEnv(twin), skip_render_check=True)


def test_spaces_are_the_same_objects(sc):
    env = DBSParallelEnv(sc, n_agents=2)
    assert env.observation_space("dbs_0") is env.observation_space("dbs_0")
    assert env.action_space("dbs_1") is env.action_space("dbs_1")
    assert env.action_space("dbs_0").n == sc.clusters.count + 1


def test_reward_zero_without_weights_and_sums_to_utility_with(sc, twin):
    seeds = train_seeds(sc, 30)
    for scen, w in ((twin, None), (sc, sc.intent.weights)):
        env = DBSGymEnv(scen, weights=w, seeds=seeds)
        rng = np.random.default_rng(1)
        for ep in range(20):
            obs, info = env.reset(seed=ep)
            total, done = 0.0, False
            while not done:
                a = int(rng.choice(np.flatnonzero(info["action_mask"])))
                obs, r, done, trunc, info = env.step(a)
                total += r
                assert env.observation_space.contains(obs)
            if w is None:
                assert total == 0.0 and "utility" not in info
            else:
                assert total == pytest.approx(info["utility"], abs=1e-12)


def test_vec_env_matches_the_core_rollout(sc):
    """Greedy through the VecEnv gives the same utilities as physical.policies.rollout."""
    pool = WorldPool(sc, eval_seeds(sc, 40), weights=sc.intent.weights)
    env = VecEnv(pool, 40, autoreset=False)
    env.reset(worlds=np.arange(40))
    util = np.full(40, np.nan)
    ret = np.zeros(40)
    while np.isnan(util).any():
        tg = env._targets
        a = greedy(pool.view, env.state, tg, env.mask)
        _, _, r, done, info = env.step(a)
        ret += r
        util = np.where(done, info["utility"], util)
    state, _ = rollout(pool.truth, greedy)
    ref = utility_of(pool.truth, pool.weights, state)
    np.testing.assert_allclose(util, ref, atol=1e-12)
    np.testing.assert_allclose(ret, ref, atol=1e-12)


def test_autoreset_keeps_running(sc):
    pool = WorldPool(sc, train_seeds(sc, 8), weights=sc.intent.weights)
    env = VecEnv(pool, 16, seed=0)
    obs, mask = env.reset()
    finished = 0
    for _ in range(40):
        a = np.where(mask[:, 1:].any(axis=1), mask[:, 1:].argmax(axis=1) + 1, 0)
        obs, mask, r, done, info = env.step(a)
        finished += int(done.sum())
        assert not env.state.done.any()  # finished slots restarted in the same call
        assert np.all((info["utility"][done] >= 0) & (info["utility"][done] <= 1))
    assert finished > 16


def test_seed_ranges_are_disjoint(sc):
    e, t, d = set(eval_seeds(sc, 1000)), set(train_seeds(sc, 1000)), set(demo_seeds(sc, 1000))
    assert not (e & t) and not (e & d) and not (t & d)


def test_link_perception_changes_the_view_not_the_truth(sc):
    """Through the scenario's sensing link the DBS knows, at launch, only the requests announced
    by its information time (900 s before): fewer than the truth, and it counts fewer served."""
    from physical.core import State, evaluate_targets

    seeds = eval_seeds(sc, 5)
    p_truth = WorldPool(sc, seeds)
    p_late = WorldPool(sc, seeds, Perception.delayed(sc))
    assert p_truth.view is p_truth.truth
    np.testing.assert_array_equal(p_truth.truth.req_t, p_late.truth.req_t)
    st = State.start(np.arange(5), sc.clusters.count)
    assert p_late.view.info(st.b, st.t).tolist() == [-900.0] * 5
    late, true = evaluate_targets(p_late.view, st), evaluate_targets(p_truth.truth, st)
    assert np.all(late.served <= true.served) and (late.served + late.pending_later).sum() < \
        (true.served + true.pending_later).sum()
