"""When the twin's learners train: the lockstep schedule (a warm-up once the historical flights are
in, then a slot every ``train_every_s`` scenario seconds, inside the barrier, so a run is
deterministic) or, with the realtime clock, continuously in a background thread; a checkpoint every
``checkpoint_every`` epochs."""

from __future__ import annotations

import threading
import time
from typing import Callable, Sequence

from .learner import Learner
from .options import TwinOptions


class Schedule:
    """``checkpoint(L)``: write learner L's checkpoint."""

    def __init__(self, learners: Sequence[Learner], opts: TwinOptions, checkpoint: Callable[[Learner], None]):
        self.learners, self.opts, self._checkpoint = learners, opts, checkpoint
        self.quiet_s = 10.0  # the warm-up waits for this long without a new demonstration
        self._lock = threading.Lock()

    def trains(self, L: Learner) -> bool:
        """L has the demonstrations to train on and epochs left."""
        o = self.opts
        return len(L.trainer.demos) >= o.min_demos and (o.max_epochs is None or L.trainer.epoch < o.max_epochs)

    def train(self, epochs: int, L: Learner | None = None) -> None:
        """Train DBS L's learner ``epochs`` epochs (default: every DBS's, in turn)."""
        for L in [L] if L is not None else self.learners:
            with self._lock:
                for _ in range(epochs):
                    if not self.trains(L):
                        break
                    t0 = time.monotonic()
                    m = L.trainer.train_epoch()
                    L.log_metrics(m, time.monotonic() - t0)
                    if L.trainer.epoch % self.opts.checkpoint_every == 0:
                        self._checkpoint(L)

    def step(self, t: float, last_demo_t: float) -> None:
        """Lockstep, at scenario time t: each learner's warm-up the first time enough
        demonstrations are there and none arrived for ``quiet_s`` (the newest came at sender's
        time ``last_demo_t``), else its slot if due."""
        o = self.opts
        for L in self.learners:
            tr = L.trainer
            if len(tr.demos) < o.min_demos:
                continue
            if tr.epoch < o.warmup_epochs and t - last_demo_t >= self.quiet_s:
                L.last_train_t = t
                self.train(o.warmup_epochs - tr.epoch, L)
            elif t - L.last_train_t >= o.train_every_s:
                L.last_train_t = t
                self.train(o.epochs_per_train, L)

    def forever(self, stop: threading.Event) -> None:
        """Realtime: an epoch of each learner that can train, in turn, until ``stop``."""
        while not stop.is_set():
            due = [L for L in self.learners if self.trains(L)]
            for L in due:
                self.train(1, L)
            if not due:
                stop.wait(0.2)
