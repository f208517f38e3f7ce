"""Networks: the actor-critic (policy [128, 64], critic [128, 64]), the discriminator
([256, 256], dropout 0.3, one logit per action) and the TorchScript export of the greedy
policy for the onboard controller.

Masking: invalid actions get the logit :data:`MASKED_LOGIT` before the softmax, so they
have probability 0 (exactly, in float32) and never win an argmax when any action is valid
(home always is).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

MASKED_LOGIT = -1e9


def mlp(n_in: int, hidden, n_out: int, dropout: float = 0.0, act=nn.Tanh) -> nn.Sequential:
    layers: list[nn.Module] = []
    d = n_in
    for h in hidden:
        layers += [nn.Linear(d, h), act()]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        d = h
    layers.append(nn.Linear(d, n_out))
    return nn.Sequential(*layers)


def _init(seq: nn.Sequential, last_gain: float):
    linears = [m for m in seq if isinstance(m, nn.Linear)]
    for m in linears[:-1]:
        nn.init.orthogonal_(m.weight, 2 ** 0.5)
        nn.init.zeros_(m.bias)
    nn.init.orthogonal_(linears[-1].weight, last_gain)
    nn.init.zeros_(linears[-1].bias)


def masked_logits(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return logits.masked_fill(~mask, MASKED_LOGIT)


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs on the observation; the actor's logits are masked."""

    def __init__(self, obs_dim: int, n_actions: int, hidden=(128, 64)):
        super().__init__()
        self.obs_dim, self.n_actions, self.hidden = obs_dim, n_actions, tuple(hidden)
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
