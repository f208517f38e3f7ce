"""The ``twin`` process: mirror, predictor, demonstrations store, GAIL trainer, actuator.

It loads the scenario in the twin role (no intent), mirrors the world from `backhaul`
reports and the DBS from `air`/up telemetry, stores every demonstration it receives (fsync'd,
reloaded on restart), trains GAIL on them (:class:`learning.gail.GailTrainer`, which never
sees a reward), checkpoints, and once a policy exists answers each telemetry with a signed
actuation on `air`/down for the DBS's predicted state at its decision time.

:class:`TwinProcess` is the wiring of a few parts, each with one job:

- :class:`physical.endpoint.Endpoint`: the links, control agent, presence and clock sync;
- :class:`twin.mirror.Mirror`: the world and the DBSs as the reports and telemetry tell them;
- :class:`twin.learner.Learner`, one per DBS: its store, trainer, checkpoint and metrics;
- :class:`twin.intake.Intake`: demonstrations encoded in the mirror's view, stored, trained on;
- :class:`twin.schedule.Schedule`: when the learners train (:class:`twin.options.TwinOptions`);
- :class:`twin.coordinator.Coordinator`: the fleet under way and its plan;
- :class:`twin.actuator.Actuator`: a decision from the view, sent signed.

Training: with the lockstep clock it runs ``warmup_epochs`` once enough demonstrations are in,
then ``epochs_per_train`` epochs every ``train_every_s`` scenario seconds, inside the barrier (so
a run is deterministic); with the realtime clock a background thread trains continuously.  A
checkpoint is written every ``checkpoint_every`` epochs (atomically: a new directory renamed into
place), with a TorchScript export of the policy (``policy.pt``) that an onboard controller can load.

State directory: ``demos.bin`` (the store), ``ckpt/`` (trainer checkpoint, policy.pt),
``seq`` (last actuation sequence number, so a restarted twin is not taken for a replay),
``metrics.csv`` (one line per epoch), ``twin.log``.

A fleet: one :class:`Learner` per DBS (its store, trainer, checkpoint and metrics under
``STATE/dbs<id>/``; ``seq`` stays at the top), each trained on its own DBS's demonstrations and
actuating that DBS on its own air link; the mirror of the world is shared.  Each DBS decides
on the joint mirrored state: the requests the others have served, as the twin reckons them from
their telemetry (:meth:`Coordinator.taken`), are out of its state, and the cluster another DBS
was sent to and reaches first is out of its mask (:meth:`Coordinator.claimed`); no intent is
read (docs/learning.md).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable

from bridge import keys
from bridge.auth import KeyRing
from bridge.messages import Demonstration, RequestReport, Stamper, Telemetry, WindReport
from learning.gail import GAILConfig, GailTrainer
from physical.endpoint import Endpoint, link_spec, own_dbs
from physical.perception import Perception

from .actuator import Actuator
from .coordinator import Coordinator
from .intake import Intake
from .learner import Learner, SeqFile, record_check
from .mirror import Mirror
from .options import TwinOptions
from .schedule import Schedule
from .store import DemoStore


class TwinProcess:
    def __init__(self, sc, transport: Any, clock: Any, state_dir: str | Path, lockstep: bool = True,
                 options: TwinOptions | None = None, config: GAILConfig | None = None,
                 echo: Callable[[str], None] = print, keys_: KeyRing | None = None,
                 on_physical: Callable[[bool, str], None] | None = None, seq_start: int | None = None,
                 **overrides):
        """``options``: how it trains and decides (:class:`twin.options.TwinOptions`), with any of
        its fields given as keywords laid over it; ``config``: the GAIL trainer's configuration
        (default: the options', :meth:`TwinOptions.gail`).  ``keys_``: the twin's KeyRing (default:
        the scenario's, :func:`physical.endpoint.keyring`).  ``on_physical(alive, instance)``: the
        physical process came or went (authenticated).  ``seq_start``: the first actuation
        sequence number (default: above the persisted one and the wall clock in microseconds, so
        no receiver takes a restarted twin's for replays)."""
        self.opts = o = dataclasses.replace(options or TwinOptions(), **overrides)
        if sc.intent is not None:
            raise ValueError("the twin loads the scenario in the twin role: it never sees the intent")
        self.sc, self.clock, self.echo, self.coordination = sc, clock, echo, o.coordination
        self.fleet = sc.scenario.fleet
        self.state_dir = Path(state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.endpoint = ep = Endpoint(sc, transport, clock, "twin", keys_)
        self.links, self.control, self.back = ep.links, ep.control, ep.back
        self.mirror = Mirror(sc, pattern_window=o.pattern_window)
        self.counters = Counter()
        # each DBS's learner, trained as it flies: on what the backhaul brings (and, once learned, the forecast)
        seen = Perception.through(sc, link_spec(sc, "backhaul", "up"))
        self.learners = [self._learner(d, up, down, config or o.gail(), seen) for d, (up, down) in enumerate(ep.air)]
        self.air_up, self.air_down = ep.air[0]
        self.coordinator = Coordinator(sc, self.mirror, self.learners, clock, lockstep)
        self.planner = self.coordinator.planner
        realtime_plan = self.coordination == "planned" and not lockstep
        self.intake = Intake(sc, self.mirror, self.learners, self.counters, o.world_every,
                             on_added=self.coordinator.fit_weights if realtime_plan else None)
        self.schedule = Schedule(self.learners, o, self.checkpoint)
        self._restore()
        self.seq = SeqFile(self.state_dir / "seq")  # above any number an earlier twin used, and time-based for a lost state
        stamp = Stamper("twin", clock, start=seq_start if seq_start is not None
                        else max(self.seq.read() + 1, time.time_ns() // 1000))
        self.actuator = Actuator(self.fleet, self.learners, self.mirror, self.coordinator, self.coordination,
                                 o.min_epochs, stamp, self.seq, self.counters)
        self.back.subscribe(keys.backhaul(self.fleet, "*"), self._on_report, accept=("physical",))
        for L in self.learners:  # each DBS's telemetry and demonstrations on its own link only
            L.up.subscribe(keys.telemetry(self.fleet, L.index), self._on_telemetry(L), accept=("physical",),
                           rule=own_dbs(L.index))
            L.up.subscribe(keys.demo(self.fleet, L.index), self._on_demo, accept=("physical",), rule=own_dbs(L.index))
        self._stop = threading.Event()
        self.mismatch: str | None = None
        self._run_stop: threading.Event | None = None
        ep.follow(lockstep, on_step=self.step, on_rejoin=self._on_rejoin, on_tick=self._on_lockstep_tick)
        self.follower = ep.lockstep
        self._thread = None
        # the presence (token and hellos) starts last, once every subscription is in place
        self.presence = ep.greet(lockstep, on_change=on_physical, on_mismatch=self._on_mismatch).start()

    def _learner(self, d: int, up, down, config: GAILConfig, seen) -> Learner:
        ld = self.state_dir if self.sc.fleet.size == 1 else self.state_dir / f"dbs{d}"
        ld.mkdir(parents=True, exist_ok=True)
        trainer = GailTrainer(self.sc, config, seed=self.opts.seed + 7919 * d, perception=seen, dbs=d)
        say = (lambda text: self.echo(f"twin: {text}")) if self.sc.fleet.size == 1 else \
            (lambda text: self.echo(f"twin: DBS {d}: {text}"))
        return Learner(d, ld, up, down, trainer, DemoStore(ld / "demos.bin", check=record_check(
            self.endpoint.limits, d), warn=self.echo), say)

    def _on_rejoin(self, instance: str) -> None:
        self.echo(f"twin: a new physical process ({instance}): following it from its next step")

    def _on_lockstep_tick(self) -> None:
        """Realtime here, and the physical process steps a lockstep clock."""
        presence = getattr(self, "presence", None)  # a tick may come before it is made
        if presence is not None:
            presence.saw_clock("lockstep")

    def _on_mismatch(self, text: str) -> None:
        """The physical process runs the other clock: say so once and stop serving."""
        if self.mismatch is None:
            self.mismatch = text
            self._stop.set()
            if self._run_stop is not None:
                self._run_stop.set()

    @property
    def trainer(self) -> GailTrainer:
        """The first DBS's trainer (the only one in a fleet of one)."""
        return self.learners[0].trainer

    @property
    def store(self) -> DemoStore:
        return self.learners[0].store

    @property
    def ready(self) -> bool:
        """Every DBS's learner has a policy to actuate with."""
        return self.actuator.ready

    # ------------------------------------------------------------------ persistence
    def _restore(self) -> None:
        """Each learner's checkpoint and stored demonstrations; what the predictor had learned
        (the mirror is the fleet's: the first DBS's checkpoint has it), and the worlds it made."""
        ck = [L.restore() for L in self.learners][0]
        if ck is not None and (ck / "pattern.json").exists():
            try:
                st = json.loads((ck / "pattern.json").read_text())
                self.mirror.learner.load_state(st)
                self.mirror.learned = {int(f) for f in st.get("learned", [])}
            except (ValueError, KeyError, TypeError) as e:
                self.echo(f"twin: {ck / 'pattern.json'}: not restored ({e})")
            self.intake.update_world(again=True)

    def checkpoint(self, L: Learner | None = None) -> None:
        """Checkpoint DBS L's learner (default: every one), with what the predictor has learned."""
        for M in [L] if L is not None else self.learners:
            M.checkpoint({**self.mirror.learner.state(), "learned": sorted(self.mirror.learned)})

    # ------------------------------------------------------------------ receiving
    def _on_report(self, key: str, msg: Any) -> None:
        if isinstance(msg, WindReport):
            self.mirror.on_wind(msg)
        elif isinstance(msg, RequestReport):
            self.mirror.on_requests(msg)
        if isinstance(msg, (WindReport, RequestReport)):
            self.coordinator.saw_report(msg)

    def _on_telemetry(self, L: Learner) -> Callable[[str, Any], None]:
        def on(key: str, msg: Any) -> None:
            if not isinstance(msg, Telemetry):
                return
            self.coordinator.forget_before(msg.flight - 1)
            self.coordinator.saw_telemetry(L.index, msg, self.mirror.predicted_state(msg))
            L.wait_answer(msg)
            self.counters["telemetry"] += 1

        return on

    def _on_demo(self, key: str, msg: Any) -> None:
        if isinstance(msg, Demonstration):  # encoded once the flight's archive has arrived (Intake)
            self.intake.queue(msg)

    # ------------------------------------------------------------------ running
    def step(self, t: float) -> None:
        """One lockstep step at scenario time t: the demonstrations that are due encoded, then the
        training that is due (:meth:`Schedule.step`), then the answers."""
        self.intake.encode(t)
        self.schedule.step(t, self.intake.last_demo_t)
        self.actuator.actuate()

    def run(self, stop: threading.Event | None = None, idle_exit_s: float | None = None) -> None:
        """Serve until ``stop`` is set (or, with ``idle_exit_s``, no tick came for that long)."""
        stop = stop or self._stop
        self._run_stop = stop
        if self.mismatch is not None:
            stop.set()
        if self.coordination == "planned" and self.follower is None:
            self.coordinator.fit_weights()  # realtime: the restored demonstrations' weights, before the first decision
        last = time.monotonic()
        if self.follower is None:
            self._thread = threading.Thread(target=self.schedule.forever, args=(stop,), daemon=True)
            self._thread.start()
        while not stop.is_set():
            if self.follower is not None:
                if self.follower.run_once(0.1):
                    last = time.monotonic()
                elif idle_exit_s is not None and time.monotonic() - last > idle_exit_s:
                    break
            else:
                self.actuator.actuate()  # a DBS waiting for an answer first; then what came in to learn from
                if not self.intake.encode(self.clock.now()) and \
                        not self.planner.step_ahead(until=self.coordinator.next_decision()):
                    time.sleep(0.02)  # nothing to answer, learn or plan ahead
        if self._thread is not None:
            self._thread.join(timeout=60)

    def refusals(self) -> dict:
        """Every payload this process refused, by gate and cause (links, control, clock, hello)."""
        return self.endpoint.refusals()

    def close(self) -> None:
        self.endpoint.close()
        for L in self.learners:
            L.store.close()
