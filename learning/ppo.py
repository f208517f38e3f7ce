"""PPO: the paper's full-knowledge baseline, and the generator of GAIL.

Pure pieces first (``compute_gae``, ``ppo_loss``, ``collect_rollout``, ``ppo_update``),
then :class:`PPOTrainer`, which reads top to bottom: collect ``steps_per_epoch`` steps from
a :class:`~learning.vec_env.VecEnv` whose pool carries the intent (reward ``w_k mu_k``),
compute GAE, run ``update_epochs`` passes of clipped-surrogate minibatch updates.
GAIL (:mod:`learning.gail`) reuses ``collect_rollout`` / ``ppo_update`` with the
discriminator's reward in place of the environment's.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from physical.perception import Perception

from .nets import MASKED_LOGIT, ActorCritic, tanh_linears
from .vec_env import VecEnv, WorldPool, train_seeds


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (defaults: the paper's training table unless noted)."""

    lr: float = 3e-4
    """Actor-critic Adam learning rate."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE coefficient lambda."""
    clip: float = 0.2
    """PPO clipping parameter epsilon."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    ent_coef: float = 0.05
    """Entropy coefficient."""
    max_grad_norm: float = 0.5
    """Gradient clipping norm."""
    minibatch_size: int = 128
    """PPO minibatch size."""
    update_epochs: int = 10
    """PPO update repetitions over each rollout."""
    epochs: int = 300
    """Training epochs."""
    steps_per_epoch: int = 4000
    """Environment steps per epoch (n_envs x rollout length, rounded up)."""
    n_envs: int = 400
    """Parallel episodes in the vectorized core (not in the paper; 400 rather than 80 pays: fewer,
    larger env steps per epoch, held-out utility at least as good, docs/learning.md), at most
    ``steps_per_epoch / MIN_ROLLOUT`` (:meth:`rollout_envs`)."""
    hidden: tuple = (128, 64)
    """Policy and critic hidden layers."""
    train_worlds: int = 4096
    """World realisations in the training pool (seeds from the training range; not in the paper)."""
    norm_adv: bool = True
    """Normalise advantages per minibatch (not in the paper; the common PPO default)."""
    ent_coef_final: float | None = None
    """If set, the entropy coefficient decays linearly to this over the epochs (not in the paper)."""
    torch_threads: int = 1
    """torch intra-op threads (measured: 1 is faster than 2 on this 2-core machine, docs/learning.md)."""
    policy: str = "mlp"
    """Network: ``mlp`` (the paper's) or ``sets`` (:class:`learning.nets.ClusterSets`, permutation-
    equivariant over clusters, width ``hidden[-1]``; measured, not adopted: docs/learning.md)."""

    MIN_ROLLOUT = 10
    """Steps every env runs per epoch at least (two flights or more): short epochs get fewer envs."""

    def rollout_envs(self) -> int:
        """The envs an epoch runs: ``n_envs``, fewer if the epoch is too short for each to run
        ``MIN_ROLLOUT`` steps."""
        return max(1, min(self.n_envs, self.steps_per_epoch // self.MIN_ROLLOUT))

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_dict(cls, d: dict) -> "PPOConfig":
        d = dict(d)
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        return cls(**{k: v for k, v in d.items() if k in {f.name for f in dataclasses.fields(cls)}})


def compute_gae(rewards, values, dones, last_values, gamma: float, lam: float):
    """Generalised advantage estimation over a (T, N) rollout.

    ``dones[t]`` is True when the episode ended with the action of step t (the next
    observation belongs to a new episode, so nothing is bootstrapped across it);
    ``last_values`` (N,) is V of the observation after the last step.
    Returns (advantages, returns), both (T, N).
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    dones = np.asarray(dones, dtype=bool)
    T = rewards.shape[0]
    adv = np.zeros_like(rewards)
    last = np.zeros(rewards.shape[1:])
    for t in reversed(range(T)):
        nxt = last_values if t == T - 1 else values[t + 1]
        nonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * nxt * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    return adv, adv + values


def _ppo_terms(new_logp, old_logp, advantages, new_values, returns, entropy, clip: float, vf_coef: float,
               ent_coef: float):
    """-> (total loss, tensor of [pg, v, entropy, clipfrac, approx_kl]) (see :func:`ppo_loss`)."""
    ratio = torch.exp(new_logp - old_logp)
    pg = torch.max(-advantages * ratio, -advantages * torch.clamp(ratio, 1 - clip, 1 + clip)).mean()
    v = 0.5 * ((new_values - returns) ** 2).mean()
    ent = entropy.mean()
    total = pg - ent_coef * ent + vf_coef * v
    with torch.no_grad():
        parts = torch.stack([pg, v, ent, ((ratio - 1).abs() > clip).float().mean(),
                             ((ratio - 1) - torch.log(ratio)).mean()])
    return total, parts


PARTS = ("pg_loss", "v_loss", "entropy", "clipfrac", "approx_kl")


def ppo_loss(new_logp, old_logp, advantages, new_values, returns, entropy, clip: float, vf_coef: float,
             ent_coef: float):
    """Clipped-surrogate PPO loss -> (total, parts dict).

    ``total = pg - ent_coef * mean(entropy) + vf_coef * 0.5 * mean((V - R)^2)`` with
    ``pg = mean(max(-A r, -A clip(r, 1 - eps, 1 + eps)))``, ``r = exp(new_logp - old_logp)``.
    """
    total, parts = _ppo_terms(new_logp, old_logp, advantages, new_values, returns, entropy, clip, vf_coef, ent_coef)
    return total, dict(zip(PARTS, parts.tolist()))


@dataclass
class Rollout:
    """A (T, N) rollout: observations, masks, actions, log-probs, values, rewards, dones,
    plus the value after the last step and the utilities of episodes finished in it."""

    obs: np.ndarray
    mask: np.ndarray
    actions: np.ndarray
    logp: np.ndarray
    values: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    last_values: np.ndarray
    utilities: np.ndarray
    lengths: np.ndarray


def collect_rollout(env: VecEnv, model: ActorCritic, n_steps: int, generator: torch.Generator) -> Rollout:
    """Step ``env`` ``n_steps`` times with the sampling policy (env must have been reset)."""
    N, D, A = env.n_envs, env.obs_dim, env.n_actions
    obs = np.empty((n_steps, N, D), np.float32)
    mask = np.empty((n_steps, N, A), bool)
    act = np.empty((n_steps, N), np.int64)
    logp = np.empty((n_steps, N), np.float32)
    val = np.empty((n_steps, N), np.float32)
    rew = np.empty((n_steps, N))
    done = np.empty((n_steps, N), bool)
    util = np.empty((n_steps, N))
    length = np.empty((n_steps, N), np.int64)
    for t in range(n_steps):
        obs[t], mask[t] = env.obs, env.mask
        a, lp, v = model.act(torch.from_numpy(obs[t]), torch.from_numpy(mask[t]), generator=generator)
        act[t], logp[t], val[t] = a.numpy(), lp.numpy(), v.numpy()
        rew[t], done[t], util[t], length[t], _ = env.advance(act[t])
    with torch.no_grad():
        last = model.value(torch.from_numpy(env.obs)).numpy()
    return Rollout(obs, mask, act, logp, val, rew, done, last, util[done], length[done])


def _forward(linears, x):
    """A tanh MLP's output and the input of each of its layers."""
    inputs = [x]
    for lin in linears[:-1]:
        x = torch.tanh(torch.addmm(lin.bias, x, lin.weight.t()))
        inputs.append(x)
    return torch.addmm(linears[-1].bias, x, linears[-1].weight.t()), inputs


def _backward(linears, inputs, grad_out) -> None:
    """Set the layers' gradients from the gradient of the loss w.r.t. the MLP's output."""
    for i in range(len(linears) - 1, -1, -1):
        lin = linears[i]
        lin.weight.grad = grad_out.t() @ inputs[i]
        lin.bias.grad = grad_out.sum(0)
        if i:
            grad_out = (grad_out @ lin.weight) * (1.0 - inputs[i] * inputs[i])


@torch.no_grad()
def ppo_gradients(model: ActorCritic, obs, mask, actions, old_logp, advantages, returns, clip: float,
                  vf_coef: float, ent_coef: float):
    """The gradients of :func:`ppo_loss` for an :class:`ActorCritic` of tanh MLPs, set on its
    parameters by hand (the chain rule written out: one forward and one backward pass of
    plain matrix products, without autograd's graph); -> the parts tensor of ``_ppo_terms``.

    With ``r = exp(logp - old)``: d pg / d logp = -A r / B where the unclipped term is the
    max (0 where the clipped one is), d logp / d logits = onehot - p, d H / d logits =
    -p (log p + H), d v / d V = (V - R) / B; masked logits get none."""
    actor, critic = tanh_linears(model.actor), tanh_linears(model.critic)
    B = obs.shape[0]
    z, a_in = _forward(actor, obs)
    v, c_in = _forward(critic, obs)
    v = v.squeeze(-1)
    logp_all = torch.log_softmax(z.masked_fill(~mask, MASKED_LOGIT), dim=-1)
    p = logp_all.exp()
    entropy = -(p * logp_all).sum(-1)
    logp = logp_all.gather(-1, actions[:, None]).squeeze(-1)
    ratio = torch.exp(logp - old_logp)
    unclipped = -advantages * ratio
    clipped = -advantages * torch.clamp(ratio, 1 - clip, 1 + clip)
    g = torch.where(unclipped >= clipped, unclipped, 0.0) / B  # d loss / d logp
    grad_z = p * ((ent_coef / B) * (logp_all + entropy[:, None]) - g[:, None])
    grad_z.scatter_add_(1, actions[:, None], g[:, None])
    grad_z.masked_fill_(~mask, 0.0)
    _backward(actor, a_in, grad_z)
    _backward(critic, c_in, ((vf_coef / B) * (v - returns))[:, None])
    pg = torch.maximum(unclipped, clipped).mean()
    return torch.stack([pg, 0.5 * ((v - returns) ** 2).mean(), entropy.mean(),
                        ((ratio - 1).abs() > clip).float().mean(), ((ratio - 1) - torch.log(ratio)).mean()])


def clip_grad_norm(params: list, max_norm: float) -> None:
    """``torch.nn.utils.clip_grad_norm_`` (the norm over every gradient there is)."""
    grads = [p.grad for p in params if p.grad is not None]
    norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
    torch._foreach_mul_(grads, torch.clamp(max_norm / (norm + 1e-6), max=1.0))


def ppo_update(model: ActorCritic, opt: torch.optim.Optimizer, ro: Rollout, rewards, cfg, ent_coef: float,
               generator: torch.Generator) -> dict:
    """GAE on ``rewards`` (T, N) then ``cfg.update_epochs`` passes of minibatch PPO.

    Each pass gathers the rollout once in the order of a fresh permutation, so every
    minibatch is a contiguous slice of it (a view, no copy); the gradients of an actor-critic
    of tanh MLPs are computed by :func:`ppo_gradients` (any other model: autograd on
    :func:`ppo_loss`); the loss parts are summed as tensors and read once at the end."""
    adv, ret = compute_gae(rewards, ro.values, ro.dones, ro.last_values, cfg.gamma, cfg.gae_lambda)
    n = adv.size
    data = (torch.from_numpy(ro.obs.reshape(n, -1)), torch.from_numpy(ro.mask.reshape(n, -1)),
            torch.from_numpy(ro.actions.reshape(n)), torch.from_numpy(ro.logp.reshape(n)),
            torch.from_numpy(adv.reshape(n).astype(np.float32)), torch.from_numpy(ret.reshape(n).astype(np.float32)))
    params = [p for p in model.parameters() if p.requires_grad]
    by_hand = isinstance(model, ActorCritic) and None not in (tanh_linears(model.actor), tanh_linears(model.critic))
    parts_sum = torch.zeros(len(PARTS))
    count = 0
    mb = cfg.minibatch_size
    for _ in range(cfg.update_epochs):
        perm = torch.randperm(n, generator=generator)
        obs, mask, act, old_logp, advs, rets = (x[perm] for x in data)
        for s in range(0, n, mb):
            a = advs[s:s + mb]
            if cfg.norm_adv and len(a) > 1:
                a = (a - a.mean()) / (a.std() + 1e-8)
            if by_hand:
                parts = ppo_gradients(model, obs[s:s + mb], mask[s:s + mb], act[s:s + mb], old_logp[s:s + mb], a,
                                      rets[s:s + mb], cfg.clip, cfg.vf_coef, ent_coef)
            else:
                new_logp, entropy, value = model.evaluate(obs[s:s + mb], mask[s:s + mb], act[s:s + mb])
                loss, parts = _ppo_terms(new_logp, old_logp[s:s + mb], a, value, rets[s:s + mb], entropy,
                                         cfg.clip, cfg.vf_coef, ent_coef)
                for p in params:
                    p.grad = None
                loss.backward()
            clip_grad_norm(params, cfg.max_grad_norm)
            opt.step()
            parts_sum += parts
            count += 1
    return dict(zip(PARTS, (parts_sum / max(count, 1)).tolist()))


def adam(params, **kw) -> torch.optim.Adam:
    """Adam with its fused kernel (one call updates every parameter; the same algorithm)."""
    return torch.optim.Adam(params, fused=True, **kw)


def entropy_coef(cfg, epoch: int) -> float:
    if cfg.ent_coef_final is None or cfg.epochs <= 1:
        return cfg.ent_coef
    f = min(epoch / (cfg.epochs - 1), 1.0)
    return cfg.ent_coef + f * (cfg.ent_coef_final - cfg.ent_coef)


def save_atomic(state: dict, path) -> None:
    """``torch.save`` through a temporary file renamed over ``path``: a run killed while saving
    leaves the previous checkpoint whole."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def read_checkpoint(directory) -> dict:
    """The state :class:`PPOTrainer` or :class:`~learning.gail.GailTrainer` saved in
    ``directory/checkpoint.pt``; :func:`checkpoint_kind` tells which, and for how many clusters."""
    return torch.load(Path(directory) / "checkpoint.pt", weights_only=False)


def checkpoint_kind(state: dict) -> tuple[str, int]:
    """``(algo, n_clusters)`` of a checkpoint's state; older checkpoints without the two keys
    are told apart by the discriminator's presence and the actor's output size."""
    algo = state.get("algo") or ("gail" if "disc" in state else "ppo")
    n = state.get("n_clusters")
    if n is None:
        biases = [k for k in state["model"] if k.startswith("actor.") and k.endswith(".bias")]
        last = max(biases, key=lambda k: int(k.split(".")[1]))
        n = int(state["model"][last].shape[0]) - 1
    return str(algo), int(n)


class PPOTrainer:
    """PPO on the task reward: needs the intent (a physical-role scenario).

    ``train_epoch()`` runs one epoch and returns a metrics dict; ``policy_act(obs, mask)``
    is the greedy policy; ``save``/``load`` a directory; ``export_torchscript(path)``.
    ``dbs``: train DBS ``dbs`` of the scenario's fleet, alone (its origin, battery and intent:
    an onboard learner that knows nothing of the others).
    """

    algo = "ppo"

    def __init__(self, scenario, config: PPOConfig = PPOConfig(), seed: int = 0,
                 perception: Perception | None = None, weights=None, dbs: int = 0):
        if weights is None:
            if scenario.intent is None:
                raise ValueError("PPO is the full-knowledge baseline: it needs the intent (physical role)")
            from physical.fleet import member

            weights = member(scenario, dbs)[2]
        torch.set_num_threads(config.torch_threads)
        self.cfg, self.seed, self.scenario = config, seed, scenario
        self.torch_gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        pool = WorldPool(scenario, train_seeds(scenario, config.train_worlds), perception, weights, dbs)
        self.env = VecEnv(pool, config.rollout_envs(), seed=seed)
        self.env.reset()
        self.n_steps = -(-config.steps_per_epoch // self.env.n_envs)
        self.model = ActorCritic(self.env.obs_dim, self.env.n_actions, config.hidden, config.policy)
        self.opt = adam(self.model.parameters(), lr=config.lr, eps=1e-5)
        self.epoch = 0

    def train_epoch(self) -> dict:
        self.model.train()
        ro = collect_rollout(self.env, self.model, self.n_steps, self.torch_gen)
        parts = ppo_update(self.model, self.opt, ro, ro.rewards, self.cfg, entropy_coef(self.cfg, self.epoch),
                           self.torch_gen)
        self.epoch += 1
        return {"epoch": self.epoch, "train_utility": float(ro.utilities.mean()) if len(ro.utilities) else float("nan"),
                "episodes": int(len(ro.utilities)), **parts}

    @torch.no_grad()
    def policy_act(self, obs, mask) -> np.ndarray:
        """Greedy (argmax of masked logits) actions for obs (N, D) float32 and mask (N, C+1) bool."""
        return self.model.logits(torch.as_tensor(obs, dtype=torch.float32),
                                 torch.as_tensor(mask, dtype=torch.bool)).argmax(-1).numpy()

    def state_dict(self) -> dict:
        return {"algo": self.algo, "n_clusters": self.env.n_clusters,
                "model": self.model.state_dict(), "opt": self.opt.state_dict(), "epoch": self.epoch,
                "torch_gen": self.torch_gen.get_state(), "env_rng": self.env.rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), "config": dataclasses.asdict(self.cfg), "seed": self.seed}

    def load_state_dict(self, d: dict) -> None:
        """Go on from a saved state: every generator continues where it was saved (the episodes
        under way then are not saved: the environments restart, before the generators are set)."""
        self.model.load_state_dict(d["model"])
        self.opt.load_state_dict(d["opt"])
        self.epoch = d["epoch"]
        self.torch_gen.set_state(d["torch_gen"])
        self.env.reset()
        self.env.rng.bit_generator.state = d["env_rng"]
        if "torch_rng" in d:  # checkpoints from before it was saved go on without it
            torch.set_rng_state(d["torch_rng"])

    def save(self, directory) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_atomic(self.state_dict(), directory / "checkpoint.pt")
        (directory / "hyperparameters.json").write_text(self.cfg.to_json())
        return directory / "checkpoint.pt"

    def load(self, directory) -> None:
        self.load_state_dict(read_checkpoint(directory))

    def export_torchscript(self, path) -> Path:
        from .nets import export_torchscript

        return export_torchscript(self.model, path)
