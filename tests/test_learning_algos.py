"""PPO and GAIL: pure functions against hand-computed values, the discriminator's sign, the
GAIL trainer's blindness to the intent, tiny training runs, export and the CLI."""

import dataclasses
import json
import subprocess
import sys
import tempfile

import numpy as np
import pytest
import torch

from physical import scenario as scn
from learning.evaluate import eval_pool, evaluate_act, evaluate_baseline
from learning.experts import Demo, expert_demos, shuffled_actions, stack_demos
from learning.gail import GAILConfig, GailTrainer, discriminator_loss, reward_from_logits_expert_is_high
from learning.nets import ActorCritic, Discriminator
from learning.ppo import PPOConfig, PPOTrainer, compute_gae, ppo_loss

from tests.model_fixtures import PAPER, paper  # noqa: E402
TINY = PPOConfig(epochs=12, steps_per_epoch=2000, n_envs=50, train_worlds=256, update_epochs=4)


@pytest.fixture(scope="module")
def sc():
    return paper()


@pytest.fixture(scope="module")
def twin():
    return paper(role="twin")


@pytest.fixture(scope="module")
def demos(sc):
    return expert_demos(sc, n=150)


@pytest.fixture(scope="module")
def pool(sc):
    return eval_pool(sc, 100)


def test_gae_hand_computed():
    adv, ret = compute_gae(rewards=[[1.0], [0.0], [2.0]], values=[[0.5], [0.4], [0.3]], dones=[[False], [True], [False]],
                           last_values=np.array([0.2]), gamma=0.9, lam=0.8)
    # t=2: 2 + .9*.2 - .3 = 1.88;  t=1 (episode ends): 0 - .4 = -.4;  t=0: 1 + .9*.4 - .5 + .9*.8*(-.4) = .572
    np.testing.assert_allclose(adv[:, 0], [0.572, -0.4, 1.88], atol=1e-12)
    np.testing.assert_allclose(ret[:, 0], [1.072, 0.0, 2.18], atol=1e-12)


def test_ppo_loss_hand_computed():
    ratio = torch.tensor([1.5, 0.5])
    total, parts = ppo_loss(torch.log(ratio), torch.zeros(2), torch.tensor([1.0, -1.0]), torch.tensor([1.0, 2.0]),
                            torch.zeros(2), torch.tensor([0.5, 1.5]), clip=0.2, vf_coef=0.5, ent_coef=0.01)
    # pg: max(-1.5, -1.2) = -1.2 and max(0.5, 0.8) = 0.8 -> -0.2;  v: 0.5 * mean(1, 4) = 1.25;  ent 1.0
    assert parts["pg_loss"] == pytest.approx(-0.2)
    assert parts["v_loss"] == pytest.approx(1.25)
    assert float(total) == pytest.approx(-0.2 - 0.01 * 1.0 + 0.5 * 1.25)
    assert parts["clipfrac"] == pytest.approx(1.0)


def test_discriminator_loss_and_reward_sign():
    loss, acc = discriminator_loss(torch.zeros(3), torch.zeros(3))
    assert float(loss) == pytest.approx(2 * np.log(2))
    # trained on states where the expert picks action 1 and the policy action 2, the reward
    # (the expert-is-high logit) is positive for the expert's pair and negative for the policy's
    torch.manual_seed(0)
    disc = Discriminator(4, 3, (32, 32), dropout=0.0)
    opt = torch.optim.Adam(disc.parameters(), lr=1e-2)
    obs = torch.randn(256, 4)
    e_act, p_act = torch.ones(256, dtype=torch.long), torch.full((256,), 2, dtype=torch.long)
    for _ in range(100):
        loss, acc = discriminator_loss(disc.logits_expert_is_high(obs, e_act), disc.logits_expert_is_high(obs, p_act))
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert acc["disc_acc"] > 0.95
    with torch.no_grad():
        r_e = reward_from_logits_expert_is_high(disc.logits_expert_is_high(obs, e_act))
        r_p = reward_from_logits_expert_is_high(disc.logits_expert_is_high(obs, p_act))
    assert (r_e > 0).all() and (r_p < 0).all()
    # the reward is log D - log(1 - D)
    x = torch.linspace(-8, 8, 17, dtype=torch.float64)
    d = torch.sigmoid(x)
    torch.testing.assert_close(reward_from_logits_expert_is_high(x), torch.log(d) - torch.log1p(-d))


def test_demos_are_planner_flights(sc, demos):
    o, a, m = stack_demos(demos)
    assert m[np.arange(len(a)), a].all()  # every expert action was allowed
    assert all(d.actions[-1] == 0 for d in demos)
    assert o.shape[1] == ActorCritic(o.shape[1], 6).obs_dim
    d2 = Demo.from_msg(json.loads(json.dumps(demos[0].to_msg())))
    np.testing.assert_array_equal(d2.actions, demos[0].actions)
    np.testing.assert_allclose(d2.obs, demos[0].obs)
    # replaying the demo's actions in the env reproduces the planner's utility
    from learning.vec_env import VecEnv, WorldPool

    p = WorldPool(sc, [demos[0].seed], weights=sc.intent.weights)
    env = VecEnv(p, 1, autoreset=False)
    obs, _ = env.reset(worlds=[0])
    total = 0.0
    for t, act in enumerate(demos[0].actions):
        np.testing.assert_allclose(obs[0], demos[0].obs[t])
        obs, _, r, done, info = env.step([act])
        total += r[0]
    assert done[0] and total == pytest.approx(evaluate_baseline("planner", p)[0])


def test_shuffled_demos_keep_structure(demos):
    sh = shuffled_actions(demos, np.random.default_rng(0))
    assert [len(d) for d in sh] == [len(d) for d in demos]
    a0, a1 = stack_demos(demos)[1], stack_demos(sh)[1]
    assert sorted(a0) == sorted(a1) and (a0 != a1).mean() > 0.3


def test_gail_has_no_path_to_the_intent(sc, twin, demos, tmp_path):
    with pytest.raises(ValueError, match="twin"):
        GailTrainer(sc)
    # two scenario files that differ only in the intent give bit-identical GAIL training
    text = PAPER.read_text()
    other = text.replace("weights = [1.0, 0.2, 0.7, 0.1, 0.5]", "weights = [0.1, 1.0, 0.1, 0.9, 0.3]")
    assert other != text
    (tmp_path / "b.toml").write_text(other)
    cfg = GAILConfig(ppo=dataclasses.replace(TINY, train_worlds=32, steps_per_epoch=500), disc_updates=3)
    params = []
    for path in (PAPER, tmp_path / "b.toml"):
        tw = scn.load(path, role="twin")
        assert tw.intent is None
        tr = GailTrainer(tw, cfg, seed=3)
        assert tr.env.pool.weights is None and not tr.env.has_reward
        tr.add_demonstrations(demos[:20])
        tr.train_epoch()
        params.append(torch.cat([p.detach().flatten() for p in tr.model.parameters()]))
    torch.testing.assert_close(params[0], params[1], rtol=0, atol=0)


def test_demo_window_trains_on_the_most_recent_demonstrations(twin, demos):
    cfg = GAILConfig(ppo=dataclasses.replace(TINY, train_worlds=16, steps_per_epoch=200), disc_updates=1,
                     demo_window=5)
    tr = GailTrainer(twin, cfg, seed=0)
    tr.add_demonstrations(demos[:8])
    tr.add_demonstrations(demos[8:12])
    assert len(tr.demos) == 12 and tr.training_demos() == demos[7:12]
    eo, ea, em = tr._expert_arrays()
    assert len(ea) == sum(len(d) for d in demos[7:12])
    np.testing.assert_array_equal(eo.numpy(), np.concatenate([d.obs for d in demos[7:12]]))
    tr.train_epoch()
    assert GailTrainer(twin, dataclasses.replace(cfg, demo_window=0), seed=0).training_demos() == []


def test_change_detector_finds_an_intent_change_and_not_more_of_the_same(sc, twin, demos):
    """New demonstrations against the regime's earlier ones: more flights of the same intent
    join the regime; flights under rolled weights (other clusters favoured) start a new one,
    and training then uses only them; the regime survives a checkpoint round trip."""
    from learning.experts import demo_seeds

    cfg = GAILConfig(ppo=dataclasses.replace(TINY, train_worlds=16, steps_per_epoch=200), disc_updates=1,
                     detect_change=True, change_batch=20)
    tr = GailTrainer(twin, cfg, seed=0)
    tr.add_demonstrations(demos[:100])
    tr.train_epoch()  # nothing before them: the first 100 are the regime
    tr.add_demonstrations(demos[100:150])  # the same intent
    tr.train_epoch()
    assert tr.changes == [] and tr.regime_start == 0 and tr.training_demos() == demos[:150]
    w = np.roll(np.asarray(sc.intent.weights, float), -1)
    # 100 flights after the change: with 50 the test had little power (p = 0.005 > alpha on the
    # worlds of the current per-component random streams); alpha is unchanged
    after = expert_demos(sc.with_intent(list(w)), seeds=demo_seeds(sc, 250)[150:])
    tr.add_demonstrations(after[:10])
    tr.train_epoch()  # fewer than change_batch new ones: not tested yet
    assert tr.regime_start == 0
    tr.add_demonstrations(after[10:])
    m = tr.train_epoch()
    assert tr.regime_start == 150 and len(tr.changes) == 1 and m["change_p"] < cfg.change_alpha
    assert tr.changes[0]["new"] == 100 and tr.changes[0]["reference"] == 150
    assert tr.training_demos() == after
    with tempfile.TemporaryDirectory() as d:
        tr.save(d)
        back = GailTrainer(twin, cfg, seed=0)
        back.load(d)
    assert back.regime_start == 150 and back.changes == tr.changes
    assert [d.seed for d in back.training_demos()] == [d.seed for d in after]


def test_ppo_tiny_run_improves(sc, pool):
    tr = PPOTrainer(sc, TINY, seed=0)
    before = evaluate_act(tr.policy_act, pool).mean()
    for _ in range(TINY.epochs):
        m = tr.train_epoch()
    after = evaluate_act(tr.policy_act, pool).mean()
    assert after > before + 0.05, (before, after)
    assert np.isfinite(m["pg_loss"])


def test_gail_tiny_run_improves_and_roundtrips(twin, demos, pool, tmp_path):
    cfg = GAILConfig(ppo=TINY, disc_updates=10)
    tr = GailTrainer(twin, cfg, seed=0)
    tr.add_demonstrations(demos)
    before = evaluate_act(tr.policy_act, pool).mean()
    agree0 = tr.expert_agreement()
    for _ in range(TINY.epochs):
        m = tr.train_epoch()
    after = evaluate_act(tr.policy_act, pool).mean()
    assert after > before + 0.03, (before, after)
    assert m["expert_agreement"] > agree0 + 0.05
    assert 0.0 <= m["disc_acc"] <= 1.0
    # checkpoint round trip: same greedy actions; exported TorchScript agrees too
    tr.save(tmp_path / "run")
    tr2 = GailTrainer(twin, cfg, seed=99)
    tr2.load(tmp_path / "run")
    o, a, msk = stack_demos(demos)
    np.testing.assert_array_equal(tr.policy_act(o, msk), tr2.policy_act(o, msk))
    assert len(tr2.demos) == len(demos) and tr2.epoch == tr.epoch
    path = tr.export_torchscript(tmp_path / "policy.pt")
    np.save(tmp_path / "obs.npy", o)
    np.save(tmp_path / "mask.npy", msk)
    code = ("import sys, numpy as np, torch\n"
            f"m = torch.jit.load({str(path)!r})\n"
            f"o = torch.from_numpy(np.load({str(tmp_path / 'obs.npy')!r}))\n"
            f"k = torch.from_numpy(np.load({str(tmp_path / 'mask.npy')!r}))\n"
            "a = m(o, k)\n"
            "assert a.dtype == torch.int64 and a.shape == (o.shape[0],)\n"
            "assert not any(x.split('.')[0] in ('learning', 'physical') for x in sys.modules)\n"
            "print(' '.join(map(str, a.tolist())))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path, check=True)
    np.testing.assert_array_equal(np.array(out.stdout.split(), dtype=np.int64), tr.policy_act(o, msk))


def test_cli_train_resume_export_evaluate(tmp_path, capsys):
    from learning.cli import main

    out = tmp_path / "ppo"
    common = ["--scenario", str(PAPER), "--out", str(out), "--eval-seeds", "20", "--train-worlds", "32",
              "--steps-per-epoch", "400", "--eval-every", "1"]
    assert main(["train", "ppo", "--epochs", "2", *common]) == 0
    assert main(["train", "ppo", "--epochs", "3", "--resume", *common]) == 0
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("epoch,wall_s,eval_utility") and [r.split(",")[0] for r in rows[1:]] == ["1", "2", "3"]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["config"]["lr"] == 3e-4 and cfg["config"]["epochs"] == 3
    assert main(["evaluate", "--scenario", str(PAPER), "--policy", str(out / "policy.pt"), "--seeds", "20"]) == 0
    assert main(["evaluate", "--scenario", str(PAPER), "--policy", "greedy", "--seeds", "20"]) == 0
    assert "mean normalised utility" in capsys.readouterr().out


def test_cli_bad_input_exits_2(tmp_path, capsys):
    from learning.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace("count = 5 ", "count = 0 "))
    assert main(["evaluate", "--scenario", str(bad), "--policy", "greedy"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(bad) in err and "clusters.count" in err
    assert main(["evaluate", "--scenario", str(PAPER), "--policy", str(tmp_path / "nope.pt")]) == 2
    assert "nope.pt" in capsys.readouterr().err
    assert main(["train", "ppo", "--scenario", str(PAPER), "--out", str(tmp_path / "x"), "--resume"]) == 2
    assert "checkpoint" in capsys.readouterr().err
    assert main(["solve", "--scenario", str(PAPER), "--seed", "3"]) == 0
    assert "utility" in capsys.readouterr().out
