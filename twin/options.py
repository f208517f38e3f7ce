"""How the twin trains and decides: one dataclass, the one source of the defaults of ``twin``
(twin/cli.py), :class:`twin.process.TwinProcess`, the demo's launcher (experiments/live.py) and the
experiments' live twin (experiments/harness.py), each of which names only what it sets otherwise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

from .fleet import COORDINATION, POLICIES

if TYPE_CHECKING:  # torch only when a trainer is made: launchers read these options for --help
    from learning.gail import GAILConfig


@dataclass
class TwinOptions:
    seed: int = 0
    """Training seed (DBS d's learner trains with ``seed + 7919 d``)."""
    min_demos: int = 8
    """Demonstrations a learner needs before it trains."""
    min_epochs: int = 1
    """Epochs a learner needs before it actuates (until then telemetry waits)."""
    warmup_epochs: int = 0
    """Lockstep: epochs trained at once the first time ``min_demos`` are in and none has come for
    ``quiet_s`` scenario seconds (a batch of historical flights is in)."""
    epochs_per_train: int = 1
    """Lockstep: epochs per training slot after the warm-up."""
    train_every_s: float = 600.0
    """Lockstep: scenario seconds between training slots (600: about nine a flight with its history)."""
    max_epochs: int | None = None
    """Stop training after this many epochs (None: never)."""
    checkpoint_every: int = 5
    """Epochs between checkpoints."""
    pattern_window: int = 32
    """The predictor learns from the last that many flights."""
    world_every: int = 8
    """The synthetic training worlds are made again from the learned pattern after that many more flights."""
    coordinate: str = "mirrored"
    """A fleet: one of :data:`twin.fleet.COORDINATION` (``twin --coordinate``, docs/learning.md)."""
    policy: str = "gail"
    """How the twin decides: one of :data:`twin.fleet.POLICIES` (``twin --policy``)."""
    steps_per_epoch: int | None = None
    """Generator steps per epoch (None: the paper's, :class:`learning.ppo.PPOConfig`)."""
    train_worlds: int | None = None
    """Synthetic training worlds (None: :class:`learning.ppo.PPOConfig`'s)."""
    reward: str = "positive"
    """GAIL reward (:attr:`learning.gail.GAILConfig.reward`)."""
    demo_window: int = 0
    """Train on the most recent that many demonstrations only (0: all)."""
    detect_change: bool = False
    """Find the DBS's intent changes in its demonstrations (:attr:`learning.gail.GAILConfig.detect_change`)."""

    def __post_init__(self) -> None:
        if isinstance(self.coordinate, bool):  # True: the default coordination; False: none
            self.coordinate = "mirrored" if self.coordinate else "none"
        if self.coordinate not in COORDINATION:
            raise ValueError(f"coordinate: {self.coordinate!r} is not one of {', '.join(COORDINATION)}")
        if self.policy not in POLICIES:
            raise ValueError(f"policy: {self.policy!r} is not one of {', '.join(POLICIES)}")

    @property
    def coordination(self) -> str:
        """The coordination in force: ``planned`` whenever the policy is (it plans the whole fleet)."""
        return "planned" if self.policy == "planned" else self.coordinate

    def gail(self) -> "GAILConfig":
        """The GAIL trainer's configuration these options make."""
        from learning.gail import GAILConfig

        cfg = GAILConfig(reward=self.reward, demo_window=self.demo_window, detect_change=self.detect_change)
        over = {k: v for k, v in (("steps_per_epoch", self.steps_per_epoch), ("train_worlds", self.train_worlds))
                if v is not None}
        return dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, **over)) if over else cfg
