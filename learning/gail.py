"""GAIL: imitate the DBS's demonstrated flights without ever seeing its intent or a reward.

The generator is PPO (:mod:`learning.ppo`); the discriminator ``D(s, a)``
(:class:`learning.nets.Discriminator`, one logit per action) is trained to tell expert
(s, a) pairs (label 1) from the generator's (label 0) with binary cross-entropy.

Reward and termination.  The generator's reward for a step comes from the
discriminator's logit ``l = logits_expert_is_high(s, a) = log D(s, a) - log(1 - D(s, a))``
(``D`` = probability "expert") and is given to every decision *including the final home
action*; nothing is bootstrapped past home.  Two forms, named by their sign
(``GAILConfig.reward``):

* ``positive`` (the default): ``-log(1 - D) = softplus(l) > 0``.  It never pays for ending
  early; its bias is toward flying longer, which is bounded here: the action mask and the
  DBS's energy guard end every flight within E and T, and the experts themselves fly as
  long as their energy allows.  Measured: it holds where the logit collapses (below).
* ``logit``: ``l`` itself, of either sign, so no episode length is favoured a priori and
  when to stop is judged by the discriminator through the demonstrated home action.  But
  once the discriminator wins (few demonstrations, short epochs) most steps earn a
  negative reward and a flight that goes home at launch collects one instead of four: with
  64 demonstrations it fell from 0.31 to 0.02 (docs/learning.md).

No path to the intent: :class:`GailTrainer` takes a scenario loaded in the *twin* role
(``scenario.intent is None``; a physical-role scenario is refused), builds its worlds
without weights, so its environment's reward is identically 0, and learns only from
:class:`~learning.experts.Demo` records (obs, action, mask).  Held-out utility, which does
need the intent, is computed by whoever holds it (the CLI, the experiments), not here.

The trainer is incremental and thread-safe for one training thread plus any number of
threads calling :meth:`GailTrainer.add_demonstrations` / :meth:`GailTrainer.policy_act`
(the twin's actuator uses a copy of the policy swapped in at the end of each epoch).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from physical.perception import Perception

from .experts import Demo, stack_demos
from .nets import ActorCritic, Discriminator, export_torchscript, masked_logits
from .ppo import PPOConfig, adam, collect_rollout, entropy_coef, ppo_update, read_checkpoint, save_atomic
from .vec_env import VecEnv, WorldPool, train_seeds


@dataclass(frozen=True)
class GAILConfig:
    """GAIL hyperparameters (defaults: the paper's training table unless noted)."""

    ppo: PPOConfig = field(default_factory=PPOConfig)
    """The generator's PPO hyperparameters (lr 3e-4, gamma 0.99, GAE 0.95, clip 0.2, ...)."""
    disc_lr: float = 1e-4
    """Discriminator Adam learning rate."""
    disc_hidden: tuple = (256, 256)
    """Discriminator hidden layers."""
    disc_dropout: float = 0.3
    """Discriminator dropout rate."""
    disc_updates: int = 30
    """Discriminator updates per epoch."""
    expert_batch_size: int = 512
    """Expert minibatch size per discriminator update (the generator minibatch has the same size)."""
    replay_size: int = 20000
    """Generator (s, a) replay buffer the discriminator samples from (most recent steps)."""
    reward_clip: float = 10.0
    """The logit reward is clipped to [-reward_clip, reward_clip] (not in the paper)."""
    reward: str = "positive"
    """Generator reward from ``D``: ``positive`` = -log(1 - D) (> 0: never pays for ending early;
    the energy guard bounds episode length), ``logit`` = log D - log(1 - D) (either sign; collapses
    to going home at launch when the discriminator wins, see the module docstring)."""
    demo_window: int = 0
    """Train on the most recent ``demo_window`` demonstrations only (0 = all of them; not in the
    paper).  A twin whose DBS changed its intent otherwise keeps imitating the old flights."""
    detect_change: bool = False
    """Find the DBS's intent changes in its demonstrations instead of being told (not in the
    paper): a batch of at least ``change_batch`` newly arrived demonstrations that visits the
    clusters significantly differently from the current regime's earlier ones (permutation
    test, p < ``change_alpha``) starts a new regime, and training uses that regime's
    demonstrations only (see :meth:`GailTrainer.detect_change`)."""
    change_batch: int = 10
    """New demonstrations needed before they are tested against the regime's earlier ones."""
    change_alpha: float = 0.001
    """Significance level of the change test (it runs once per batch of new demonstrations)."""
    bc_epochs: int = 0
    """Optional behaviour-cloning warm start of the policy on the demos, in passes (not in
    the paper; 0 = off, the reported runs use 0)."""

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_dict(cls, d: dict) -> "GAILConfig":
        d = dict(d)
        if "ppo" in d:
            d["ppo"] = PPOConfig.from_dict(d["ppo"])
        if "disc_hidden" in d:
            d["disc_hidden"] = tuple(d["disc_hidden"])
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})


def _disc_terms(logits_expert, logits_policy):
    """-> (BCE loss, tensor of [expert accuracy, policy accuracy, mean accuracy])."""
    loss = (F.binary_cross_entropy_with_logits(logits_expert, torch.ones_like(logits_expert))
            + F.binary_cross_entropy_with_logits(logits_policy, torch.zeros_like(logits_policy)))
    with torch.no_grad():
        acc_e = (logits_expert > 0).float().mean()
        acc_p = (logits_policy < 0).float().mean()
    return loss, torch.stack([acc_e, acc_p, 0.5 * (acc_e + acc_p)])


DISC_STATS = ("disc_loss", "disc_acc_expert", "disc_acc_policy", "disc_acc")


def discriminator_loss(logits_expert, logits_policy):
    """BCE with expert = 1, policy = 0 on ``logits_expert_is_high`` -> (loss, accuracy dict)."""
    loss, acc = _disc_terms(logits_expert, logits_policy)
    return loss, dict(zip(DISC_STATS[1:], acc.tolist()))


def reward_from_logits_expert_is_high(logits, clip: float | None = None, kind: str = "logit"):
    """The generator's reward from the expert-is-high logit ``l = log D - log(1 - D)``:
    ``logit``: ``l`` itself; ``positive``: ``-log(1 - D) = softplus(l)``."""
    if kind == "positive":
        r = F.softplus(logits)
    elif kind == "logit":
        r = logits
    else:
        raise ValueError(f"unknown GAIL reward {kind!r}: use logit or positive")
    return r if clip is None else r.clamp(-clip, clip)


class GailTrainer:
    """Incremental GAIL on a twin-role scenario (see the module docstring).

    ``add_demonstrations(demos)``; ``train_epoch() -> metrics``; ``policy_act(obs, mask)``
    greedy actions; ``save(dir)`` / ``load(dir)``; ``export_torchscript(path)``.
    """

    algo = "gail"

    def __init__(self, scenario, config: GAILConfig = GAILConfig(), seed: int = 0,
                 perception: Perception | None = None, dbs: int = 0):
        """``dbs``: imitate DBS ``dbs`` of the scenario's fleet (its origin and battery; the
        training worlds are flown as it flies them, alone)."""
        if scenario.intent is not None:
            raise ValueError("GAIL never sees the intent: build the trainer from the twin-role scenario "
                             "(physical.scenario.load(path, role='twin'))")
        cfg = config.ppo
        torch.set_num_threads(cfg.torch_threads)
        self.cfg, self.seed, self.dbs = config, seed, dbs
        self.torch_gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        pool = WorldPool(scenario, train_seeds(scenario, cfg.train_worlds), perception, weights=None, dbs=dbs)
        assert pool.weights is None
        self.env = VecEnv(pool, cfg.rollout_envs(), seed=seed)
        self.env.reset()
        self.n_steps = -(-cfg.steps_per_epoch // self.env.n_envs)
        D, A = self.env.obs_dim, self.env.n_actions
        self.model = ActorCritic(D, A, cfg.hidden, cfg.policy)
        self.disc = Discriminator(D, A, config.disc_hidden, config.disc_dropout)
        self.opt = adam(self.model.parameters(), lr=cfg.lr, eps=1e-5)
        self.disc_opt = adam(self.disc.parameters(), lr=config.disc_lr)
        self.replay_obs = np.zeros((config.replay_size, D), np.float32)
        self.replay_act = np.zeros(config.replay_size, np.int64)
        self.replay_n = 0
        self.replay_i = 0
        self.demos: list[Demo] = []
        self._expert = None
        self._lock = threading.Lock()
        self._actor = copy.deepcopy(self.model.actor).eval()
        self.epoch = 0
        self._bc_done = False
        self.regime_start = 0
        """Index (into ``demos``) of the first demonstration of the current intent regime."""
        self._tested = 0  # demonstrations up to here have been through the change test
        self.changes: list[dict] = []
        """Detected changes: epoch, regime start, p-value, held-out and new agreement."""

    def set_world(self, scenario, perception: Perception | None = None) -> None:
        """Train from now on in worlds of ``scenario`` (a twin-role one: e.g. the twin's model of
        the world, with a learned request pattern) seen with ``perception``; the episodes start
        afresh there."""
        if scenario.intent is not None:
            raise ValueError("GAIL never sees the intent: give a twin-role scenario")
        pool = WorldPool(scenario, train_seeds(scenario, self.cfg.ppo.train_worlds), perception, weights=None,
                         dbs=self.dbs)
        self.env.set_pool(pool)
        self.env.reset()

    # -- demonstrations -------------------------------------------------------------------
    def add_demonstrations(self, demos) -> int:
        """Add completed flights (``Demo`` or their ``to_msg()`` dicts); -> total count."""
        demos = [d if isinstance(d, Demo) else Demo.from_msg(d) for d in demos]
        for d in demos:
            if d.obs.shape[1] != self.env.obs_dim or d.masks.shape[1] != self.env.n_actions:
                raise ValueError("demo does not match this scenario's observation / action sizes")
        with self._lock:
            self.demos.extend(demos)
            self._expert = None
            return len(self.demos)

    CHANGE_REFERENCE = 500
    """The change test compares new demonstrations with at most this many of the regime's latest."""

    def _window(self) -> list[Demo]:  # the caller holds the lock
        d = self.demos[self.regime_start:] if self.cfg.detect_change else self.demos
        w = self.cfg.demo_window
        return d[-w:] if w else d

    def detect_change(self) -> dict | None:
        """Test the demonstrations that arrived since the last test against the current
        regime's earlier ones; on a significant difference, start a new regime at the first
        of them.

        What is compared is what the intent decides and the twin can see: which clusters a
        flight visits (one 0/1 column per action).  The statistic is the sum over columns of
        the squared difference of the two visit frequencies over its pooled binomial variance;
        its null distribution comes from 4000 permutations of the flights (seeded by the
        trainer's seed and the count).  It needs no trained policy.  A change of the world
        that changes where the expert flies (a moved request peak) is found too: the old
        flights are then dropped as well.  Runs at the start of every epoch when
        ``detect_change`` is on; returns the change found, if any."""
        c = self.cfg
        with self._lock:
            n = len(self.demos)
            start = max(self._tested, self.regime_start)
            new = self.demos[start:]
            ref = self.demos[max(self.regime_start, start - self.CHANGE_REFERENCE):start]
        if len(new) < c.change_batch:
            return None
        self._tested = n
        if len(ref) < c.change_batch:  # too little to compare with: they join the regime
            return None
        n_act = self.env.n_actions
        x = np.array([np.bincount(d.actions, minlength=n_act) > 0 for d in ref + new], float)
        k = len(ref)

        def stat(a, b):  # a, b: (..., flights, actions)
            pool = (a.sum(-2) + b.sum(-2)) / (a.shape[-2] + b.shape[-2])
            var = pool * (1 - pool) * (1 / a.shape[-2] + 1 / b.shape[-2])
            d2 = (a.mean(-2) - b.mean(-2)) ** 2
            return np.where(var > 1e-12, d2 / np.maximum(var, 1e-12), 0.0).sum(-1)

        obs = float(stat(x[:k], x[k:]))
        rng = np.random.default_rng([self.seed, n])
        hits = 0
        for _ in range(8):  # 8 x 500 permutations, in chunks to bound memory
            idx = rng.permuted(np.tile(np.arange(len(x)), (500, 1)), axis=1)
            xp = x[idx]
            hits += int(np.sum(stat(xp[:, :k], xp[:, k:]) >= obs - 1e-9))
        p = (1 + hits) / (1 + 4000)
        if p >= c.change_alpha:
            return None
        change = {"epoch": self.epoch, "regime_start": start, "p": p, "statistic": obs, "reference": k,
                  "new": len(new)}
        with self._lock:
            self.regime_start = start
            self._expert = None
        self.changes.append(change)
        return change

    def training_demos(self) -> list[Demo]:
        """The demonstrations the next epoch trains on (with ``detect_change``, the current
        regime's; of those, the ``demo_window`` most recent)."""
        with self._lock:
            return list(self._window())

    def _expert_arrays(self):
        with self._lock:
            if self._expert is None and self.demos:
                o, a, m = stack_demos(self._window())
                self._expert = (torch.from_numpy(o), torch.from_numpy(a), torch.from_numpy(m))
            return self._expert

    # -- training -------------------------------------------------------------------------
    def _add_replay(self, obs, act):
        n = len(act)
        cap = len(self.replay_act)
        idx = (self.replay_i + np.arange(n)) % cap
        self.replay_obs[idx], self.replay_act[idx] = obs, act
        self.replay_i = (self.replay_i + n) % cap
        self.replay_n = min(self.replay_n + n, cap)

    def _bc(self, eo, ea, masks, passes):
        n = len(ea)
        for _ in range(passes):
            perm = torch.randperm(n, generator=self.torch_gen)
            for s in range(0, n, self.cfg.ppo.minibatch_size):
                i = perm[s:s + self.cfg.ppo.minibatch_size]
                loss = F.cross_entropy(self.model.logits(eo[i], masks[i]), ea[i])
                self.opt.zero_grad()
                loss.backward()
                self.opt.step()

    def train_epoch(self) -> dict:
        """One epoch: generator rollout, ``disc_updates`` discriminator steps, PPO on the logit reward."""
        change = self.detect_change() if self.cfg.detect_change else None
        expert = self._expert_arrays()
        if expert is None:
            raise RuntimeError("no demonstrations yet: call add_demonstrations() first")
        eo, ea, em = expert
        c, pc = self.cfg, self.cfg.ppo
        if c.bc_epochs and not self._bc_done:
            self._bc(eo, ea, em, c.bc_epochs)
            self._bc_done = True
        self.model.train()
        ro = collect_rollout(self.env, self.model, self.n_steps, self.torch_gen)
        T, N = ro.actions.shape
        flat_o, flat_a = ro.obs.reshape(T * N, -1), ro.actions.reshape(-1)
        self._add_replay(flat_o, flat_a)
        # discriminator: each update scores an expert and a generator minibatch in one pass
        self.disc.train()
        bs = c.expert_batch_size
        batch_obs = torch.empty((2 * bs, self.env.obs_dim))
        sums = torch.zeros(len(DISC_STATS))
        for _ in range(c.disc_updates):
            ie = torch.randint(len(ea), (bs,), generator=self.torch_gen)
            ip = self.rng.integers(0, self.replay_n, size=bs)
            torch.index_select(eo, 0, ie, out=batch_obs[:bs])
            np.take(self.replay_obs, ip, axis=0, out=batch_obs[bs:].numpy())
            actions = torch.cat([ea[ie], torch.from_numpy(self.replay_act[ip])])
            logits = self.disc.logits_expert_is_high(batch_obs, actions)
            loss, acc = _disc_terms(logits[:bs], logits[bs:])
            self.disc_opt.zero_grad()
            loss.backward()
            self.disc_opt.step()
            sums += torch.cat([loss.detach()[None], acc])
        stats = dict(zip(DISC_STATS, (sums / c.disc_updates).tolist()))
        # generator reward from the discriminator (eval mode: no dropout)
        self.disc.eval()
        with torch.no_grad():
            lg = self.disc.logits_expert_is_high(torch.from_numpy(flat_o), torch.from_numpy(flat_a))
            rew = reward_from_logits_expert_is_high(lg, c.reward_clip, c.reward).numpy().reshape(T, N).astype(np.float64)
        parts = ppo_update(self.model, self.opt, ro, rew, pc, entropy_coef(pc, self.epoch), self.torch_gen)
        self.epoch += 1
        with self._lock:
            self._actor = copy.deepcopy(self.model.actor).eval()
        agree = self.expert_agreement()
        if change is not None:
            stats["change_p"] = change["p"]
        return {"epoch": self.epoch, "disc_reward": float(rew.mean()),
                "episode_length": float(ro.lengths.mean()) if len(ro.lengths) else float("nan"),
                "expert_agreement": agree, **stats, **parts}

    # -- using the policy -----------------------------------------------------------------
    @torch.no_grad()
    def policy_act(self, obs, mask) -> np.ndarray:
        """Greedy actions (argmax of masked logits) of the last completed epoch's policy."""
        with self._lock:
            actor = self._actor
        lg = masked_logits(actor(torch.as_tensor(obs, dtype=torch.float32)), torch.as_tensor(mask, dtype=torch.bool))
        return lg.argmax(-1).numpy()

    def expert_agreement(self) -> float:
        """Fraction of demonstrated decisions where the greedy policy picks the expert's action."""
        with self._lock:
            demos = list(self.demos)
        if not demos:
            return float("nan")
        o, a, m = stack_demos(demos)
        return float((self.policy_act(o, m) == a).mean())

    def export_torchscript(self, path) -> Path:
        return export_torchscript(self.model, path)

    # -- checkpoints ----------------------------------------------------------------------
    def save(self, directory) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        with self._lock:
            demos = [d.to_msg() for d in self.demos]
        state = {"algo": self.algo, "n_clusters": self.env.n_clusters,
                 "model": self.model.state_dict(), "disc": self.disc.state_dict(), "opt": self.opt.state_dict(),
                 "disc_opt": self.disc_opt.state_dict(), "epoch": self.epoch, "torch_gen": self.torch_gen.get_state(),
                 "rng": self.rng.bit_generator.state, "env_rng": self.env.rng.bit_generator.state,
                 "torch_rng": torch.get_rng_state(), "replay": (self.replay_obs[: self.replay_n].copy(), self.replay_act[: self.replay_n].copy(),
                            self.replay_i), "bc_done": self._bc_done, "demos": demos,
                 "regime": {"start": self.regime_start, "tested": self._tested, "changes": self.changes},
                 "config": dataclasses.asdict(self.cfg), "seed": self.seed}
        save_atomic(state, directory / "checkpoint.pt")
        (directory / "hyperparameters.json").write_text(self.cfg.to_json())
        return directory / "checkpoint.pt"

    def load(self, directory) -> None:
        """Go on from a checkpoint: every generator continues where it was saved (the episodes
        under way then are not saved: the environments restart, before the generators are set)."""
        self.load_state_dict(read_checkpoint(directory))

    def load_state_dict(self, d: dict) -> None:
        """:meth:`load` from a checkpoint's state already read (:func:`learning.ppo.read_checkpoint`)."""
        self.model.load_state_dict(d["model"])
        self.disc.load_state_dict(d["disc"])
        self.opt.load_state_dict(d["opt"])
        self.disc_opt.load_state_dict(d["disc_opt"])
        self.epoch = d["epoch"]
        self.torch_gen.set_state(d["torch_gen"])
        self.rng.bit_generator.state = d["rng"]
        self.env.reset()
        self.env.rng.bit_generator.state = d["env_rng"]
        if "torch_rng" in d:  # the discriminator's dropout; checkpoints from before it was saved go on without it
            torch.set_rng_state(d["torch_rng"])
        ro, ra, ri = d["replay"]
        self.replay_n = len(ra)
        self.replay_obs[: self.replay_n], self.replay_act[: self.replay_n], self.replay_i = ro, ra, ri
        self._bc_done = d["bc_done"]
        reg = d.get("regime", {})
        self.regime_start, self._tested = int(reg.get("start", 0)), int(reg.get("tested", 0))
        self.changes = list(reg.get("changes", []))
        with self._lock:
            self.demos = [Demo.from_msg(m) for m in d["demos"]]
            self._expert = None
            self._actor = copy.deepcopy(self.model.actor).eval()
