"""The twin's learning without the link: what the live twin does with the flights it watches,
done on worlds drawn offline (Fig. 2's epoch-by-epoch protocol, the cluster sweep's models,
``learning train gail --perception live``).

The live twin (twin/process.py) learns the request pattern from the flights whose archives
crossed `backhaul`, encodes each demonstration decision in its view of that flight as it was
then (the backhaul's information time plus the forecast of the requests not yet announced),
and trains its GAIL in synthetic worlds of its learned pattern seen the same way.
:class:`OfflineTwin` does the same from worlds: a flight's requests are heard at the first
report after their announcement, as the physical process's archive reports them.  It never reads the
intent, nor the scenario's pattern keys: only the worlds' requests, as the link would carry
them.
"""

from __future__ import annotations

from physical.endpoint import link_spec
from physical.perception import Perception

from .mirror import training_world
from .predictor import PatternLearner


def flight_log(world, report_interval_s: float, history_s: float) -> dict[int, list[tuple[float, float]]]:
    """A finished flight's requests as the twin receives them in the flight's archive: per
    cluster, (request time, time of the report that named it: physical.perception.report_time)."""
    from physical.perception import report_time

    heard = report_time(world.announce_t, report_interval_s, history_s)
    out: dict[int, list[tuple[float, float]]] = {}
    for c, t, h in zip(world.user_cluster, world.request_t, heard):
        out.setdefault(int(c), []).append((float(t), float(h)))
    return out


class OfflineTwin:
    """The twin's pattern and views, learned from flights given as worlds.

    ``sc``: the physical-role scenario the flights are drawn from (only its worlds' requests
    are read); ``twin_sc``: the twin-role one (its map, links and DBS; the world model's base).
    ``forecast``: whether the twin forecasts (False: it sees the backhaul's reports only, as a
    twin with no predictor)."""

    def __init__(self, sc, twin_sc, window: int = 32, forecast: bool = True):
        if twin_sc.intent is not None:
            raise ValueError("the twin is built from the twin-role scenario")
        self.sc, self.twin_sc, self.forecast = sc, twin_sc, forecast
        self.learner = PatternLearner(twin_sc.clusters.count, window=window,
                                      report_interval_s=twin_sc.live.report_interval_s)

    @classmethod
    def from_checkpoint(cls, sc, twin_sc, ckpt_dir, window: int = 32) -> "OfflineTwin":
        """The twin as a live twin's checkpoint left it (the pattern its predictor had learned,
        ``pattern.json``; none if it kept none)."""
        import json
        from pathlib import Path

        tw = cls(sc, twin_sc, window=window)
        f = Path(ckpt_dir) / "pattern.json"
        if f.is_file():
            tw.learner.load_state(json.loads(f.read_text()))
        return tw

    def watch(self, seeds) -> None:
        """Learn the pattern from the flights on worlds ``seeds`` of ``sc`` (in order)."""
        from physical.world import make_world

        for s in seeds:
            self.learner.add_flight(flight_log(make_world(self.sc, int(s)), self.twin_sc.live.report_interval_s,
                                               self.twin_sc.wind.history_s))

    @property
    def pattern(self):
        return self.learner.pattern() if self.forecast else None

    def view(self, sc=None):
        """What the twin sees of worlds of ``sc`` (default: the flights' scenario): the
        backhaul's reports plus, once learned, the forecast of its pattern."""
        sc = sc or self.sc
        return Perception.through(sc, link_spec(sc, "backhaul", "up"), forecast=self.pattern)

    def demos(self, seeds=None, n: int | None = None, sc=None):
        """The planner's flights on worlds of ``sc`` (default: the flights' scenario), encoded
        in the twin's view (the twin has watched them: call :meth:`watch` with their seeds
        first, as the live twin learns a flight before encoding it)."""
        from learning.experts import expert_demos

        return expert_demos(sc or self.sc, seeds=seeds, n=n, perception=self.view(sc))

    def world(self):
        """The twin's world model and the view of its synthetic worlds, ``(scenario,
        perception)``: the learned pattern, each world forecast with its own; the twin-role
        scenario seen through the backhaul before a pattern is learned (or without a forecast)."""
        return training_world(self.twin_sc, self.pattern) or \
            (self.twin_sc, Perception.through(self.twin_sc, link_spec(self.twin_sc, "backhaul", "up")))

    def train_in_world(self, trainer) -> None:
        """Point a :class:`learning.gail.GailTrainer` at the twin's current world model."""
        trainer.set_world(*self.world())
