"""Networks: the actor-critic (policy [128, 64], critic [128, 64]), the discriminator
([256, 256], dropout 0.3, one logit per action) and the TorchScript export of the greedy
policy for the onboard controller.

Masking: invalid actions get the logit :data:`MASKED_LOGIT` before the softmax, so they
have probability 0 (exactly, in float32) and never win an argmax when any action is valid
(home always is).
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
from torch import nn

MASKED_LOGIT = -1e9


class Dropout(nn.Module):
    """Inverted dropout, as ``nn.Dropout``: in training each element is kept with probability
    ``1 - p`` (a uniform draw from torch's generator at least ``p``) and scaled by ``1 / (1 - p)``.
    Drawing uniforms and comparing is several times faster on a CPU than the Bernoulli draws of
    ``nn.Dropout``."""

    def __init__(self, p: float):
        super().__init__()
        self.p = float(p)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        return x * torch.rand_like(x).ge_(self.p).mul_(1.0 / (1.0 - self.p))

    def extra_repr(self) -> str:
        return f"p={self.p}"


def mlp(n_in: int, hidden, n_out: int, dropout: float = 0.0, act=nn.Tanh) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = n_in
    for h in hidden:
        layers += [nn.Linear(d, h), act()]
        if dropout > 0:
            layers.append(Dropout(dropout))
        d = h
    layers.append(nn.Linear(d, n_out))
    return nn.Sequential(*layers)


def tanh_linears(seq: nn.Module) -> list[nn.Linear] | None:
    """The Linear layers of an :func:`mlp` with tanh activations and no dropout (Linear,
    Tanh, ..., Linear), or None for any other module."""
    if not isinstance(seq, nn.Sequential) or len(seq) % 2 == 0:
        return None
    for i, m in enumerate(seq):
        if not isinstance(m, nn.Linear if i % 2 == 0 else nn.Tanh):
            return None
    return [m for m in seq if isinstance(m, nn.Linear)]


def _init(seq: nn.Sequential, last_gain: float):
    linears = [m for m in seq if isinstance(m, nn.Linear)]
    for m in linears[:-1]:
        nn.init.orthogonal_(m.weight, 2 ** 0.5)
        nn.init.zeros_(m.bias)
    nn.init.orthogonal_(linears[-1].weight, last_gain)
    nn.init.zeros_(linears[-1].bias)


def masked_logits(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return logits.masked_fill(~mask, MASKED_LOGIT)


class ClusterSets(nn.Module):
    """A permutation-equivariant network over the clusters, on the flat observation of
    :mod:`physical.observation` (its blocks read back; no other encoding), with parameters
    that do not depend on the number of clusters C (read from the observation's length).

    Each ordered pair (k, j) of clusters is embedded from its two-hop and third-hop values;
    cluster k's token comes from its 12 features, whether the DBS is there, the means of its
    pairs' embeddings leaving and reaching it and the 6 global values (the 5 global features
    and being at the origin); a deep-sets layer mixes each token with the tokens' mean.
    ``out="logits"``: home's logit from the tokens' mean and the global values, cluster k's
    from its token -> (N, C + 1); ``out="value"``: the same head as home's -> (N, 1)."""

    def __init__(self, width: int = 32, out: str = "logits"):
        super().__init__()
        H = width
        self.out = out
        self.pair2 = nn.Linear(3, H)
        self.pair3 = nn.Linear(3, H, bias=False)
        self.token = nn.Linear(12 + 1 + 2 * H, H)
        self.token_global = nn.Linear(6, H, bias=False)
        self.mix = nn.Linear(H, H)
        self.mix_mean = nn.Linear(H, H, bias=False)
        self.pooled = mlp(H + 6, (H,), 1)
        self.cluster = nn.Linear(H, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        N, D = obs.shape[0], obs.shape[1]
        C = int((math.sqrt(169.0 + 24.0 * (D - 6)) - 13.0) / 12.0 + 0.5)  # obs_dim(C) = 6C^2 + 13C + 6
        glob = obs[:, :6]
        here = obs[:, 6:6 + C]
        o = 6 + C
        per = obs[:, o:o + 12 * C].reshape(N, C, 12)
        o += 12 * C
        two = obs[:, o:o + 3 * C * C].reshape(N, C, 3, C).transpose(2, 3)  # (N, k, j, 3)
        nxt = obs[:, o + 3 * C * C:].reshape(N, C, C, 3)
        off = 1.0 - torch.eye(C, dtype=obs.dtype, device=obs.device)[:, :, None]
        e = torch.tanh(self.pair2(two) + self.pair3(nxt)) * off  # (N, k, j, H), none for k = j
        n_other = float(max(C - 1, 1))
        tok = torch.tanh(self.token(torch.cat([per, here[..., None], e.sum(2) / n_other, e.sum(1) / n_other], dim=-1))
                         + self.token_global(glob)[:, None, :])
        h = torch.tanh(self.mix(tok) + self.mix_mean(tok.mean(1, keepdim=True)))
        pooled = self.pooled(torch.cat([h.mean(1), glob], dim=-1))
        if self.out == "value":
            return pooled
        return torch.cat([pooled, self.cluster(h).squeeze(-1)], dim=1)


class ActorCritic(nn.Module):
    """Separate actor and critic on the observation; the actor's logits are masked.

    ``arch="mlp"`` (the default, the paper's): MLPs of ``hidden`` layers.  ``arch="sets"``:
    :class:`ClusterSets` of width ``hidden[-1]`` (one policy for any number of clusters)."""

    def __init__(self, obs_dim: int, n_actions: int, hidden=(128, 64), arch: str = "mlp"):
        super().__init__()
        self.obs_dim, self.n_actions, self.hidden, self.arch = obs_dim, n_actions, tuple(hidden), arch
        if arch == "sets":
            self.actor = ClusterSets(self.hidden[-1], "logits")
            self.critic = ClusterSets(self.hidden[-1], "value")
            return
        if arch != "mlp":
            raise ValueError(f"unknown network {arch!r}: mlp or sets")
        self.actor = mlp(obs_dim, hidden, n_actions)
        self.critic = mlp(obs_dim, hidden, 1)
        _init(self.actor, 0.01)
        _init(self.critic, 1.0)

    def logits(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        return masked_logits(self.actor(obs), mask)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def dist(self, obs, mask) -> torch.distributions.Categorical:
        return torch.distributions.Categorical(logits=self.logits(obs, mask))

    def evaluate(self, obs, mask, actions):
        """-> (log-probs of ``actions``, entropies, values): what a PPO minibatch needs, the
        numbers of :meth:`dist` (without building a distribution object)."""
        logp_all = torch.log_softmax(self.logits(obs, mask), dim=-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        return logp_all.gather(-1, actions[:, None]).squeeze(-1), entropy, self.value(obs)

    @torch.no_grad()
    def act(self, obs, mask, greedy: bool = False, generator: torch.Generator | None = None):
        """-> (actions, log-probs, values) for a batch; ``greedy``: argmax of masked logits."""
        lg = self.logits(obs, mask)
        if greedy:
            a = lg.argmax(dim=-1)
        else:
            a = torch.multinomial(torch.softmax(lg, dim=-1), 1, generator=generator).squeeze(-1)
        logp = torch.log_softmax(lg, dim=-1).gather(-1, a[:, None]).squeeze(-1)
        return a, logp, self.value(obs)


class Discriminator(nn.Module):
    """D(s, a) with one output logit per action (Ho & Ermon's discrete form).

    ``logits_expert_is_high(obs, actions)``: the logit of "this (s, a) is the expert's",
    i.e. ``log D - log(1 - D)`` with ``D = sigmoid(logit)`` the probability of expert.
    """

    def __init__(self, obs_dim: int, n_actions: int, hidden=(256, 256), dropout: float = 0.3):
        super().__init__()
        self.net = mlp(obs_dim, hidden, n_actions, dropout=dropout, act=nn.ReLU)

    def logits_expert_is_high(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return self.net(obs).gather(-1, actions.long()[:, None]).squeeze(-1)


class GreedyPolicy(nn.Module):
    """The exported onboard policy: obs float32 [N, D], mask bool [N, C+1] -> actions int64 [N]."""

    def __init__(self, actor: nn.Sequential):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        logits = self.actor(obs).masked_fill(~mask, -1e9)  # MASKED_LOGIT (a literal for TorchScript)
        return logits.argmax(dim=-1).to(torch.int64)


def export_torchscript(model: ActorCritic, path) -> Path:
    """Script the greedy masked-argmax actor and save it (loadable with ``torch.jit.load`` alone)."""
    import copy

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mod = GreedyPolicy(copy.deepcopy(model.actor).cpu().eval())
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript is what the onboard loader reads
        scripted = torch.jit.script(mod)
    scripted.save(str(path))
    return path
