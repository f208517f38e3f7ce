"""The ``twin`` process: mirror, predictor, demonstrations store, GAIL trainer, actuator.

It loads the scenario in the twin role (no intent), mirrors the world from `backhaul`
reports and the DBS from `air`/up telemetry, stores every demonstration it receives (fsync'd,
reloaded on restart), trains GAIL on them (:class:`learning.gail.GailTrainer`, which never
sees a reward), checkpoints, and once a policy exists answers each telemetry with a signed
actuation on `air`/down for the DBS's predicted state at its decision time.

Training: with the lockstep clock it runs ``warmup_epochs`` once enough demonstrations are
in, then ``epochs_per_train`` epochs every ``train_every_s`` scenario seconds, inside the barrier (so a run is deterministic); with the
realtime clock a background thread trains continuously.  A checkpoint is written every
``checkpoint_every`` epochs (atomically: a new directory renamed into place), with a
TorchScript export of the policy (``policy.pt``) that an onboard controller can load.

State directory: ``demos.bin`` (the store), ``ckpt/`` (trainer checkpoint, policy.pt),
``seq`` (last actuation sequence number, so a restarted twin is not taken for a replay),
``metrics.csv`` (one line per epoch), ``twin.log``.

A fleet: one :class:`Learner` per DBS (its store, trainer, checkpoint and metrics under
``STATE/dbs<id>/``; ``seq`` stays at the top), each trained on its own DBS's demonstrations and
actuating that DBS on its own air link; the mirror of the world is shared.  Each DBS decides
on the joint mirrored state: the requests the others have served, as the twin reckons them from
their telemetry (:meth:`TwinProcess.taken`), are out of its state, and the cluster another DBS
was sent to and reaches first is out of its mask (:meth:`TwinProcess.claimed`); no intent is
read (docs/learning.md).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import shutil
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable


import numpy as np

from bridge import keys
from bridge.auth import KeyRing
from bridge.control import ControlAgent
from bridge.link import FaultyLink
from bridge.lockstep import LockstepFollower, follow_time, link_id
from bridge.messages import Actuation, Demonstration, RequestReport, Stamper, Telemetry, WindReport
from bridge.presence import Presence
from learning.experts import Demo
from learning.gail import GAILConfig, GailTrainer
from physical.process import keyring, limits_of, link_spec, own_dbs

from .fleet import COORDINATION, POLICIES, Planner
from .mirror import Mirror
from .store import DemoStore

log = logging.getLogger("twin")

PLAN_SHARE = 0.25
"""With the realtime clock, the share of ``live.actuation_timeout_s`` a fleet's plan may take (the
link's delay both ways and the DBS's own wait are the rest)."""


def demo_record(msg: Demonstration, obs=None, masks=None) -> dict:
    """The stored record of a demonstration: the decisions as the twin encoded them (``obs``,
    ``masks``; default the DBS's own encoding) and the states they were made in."""
    return {"dbs": msg.dbs, "flight": msg.flight, "world_seed": msg.world_seed,
            "obs": msg.observations if obs is None else np.asarray(obs, float).tolist(),
            "actions": msg.actions, "masks": msg.masks if masks is None else np.asarray(masks, int).tolist(),
            "times": msg.times, "energies": msg.energies, "served": msg.served, "seed": msg.world_seed}


def record_demo(rec: dict) -> Demo:
    return Demo.from_msg({"obs": rec["obs"], "actions": rec["actions"], "masks": rec["masks"],
                          "seed": rec.get("seed", -1)})


class Learner:
    """The twin's imitation of one DBS of the fleet: its demonstrations (and only its own), its
    GAIL trainer, its air link, the telemetry it waits to answer.  ``dir``: its part of the
    state directory (the directory itself for a fleet of one, ``dbs<id>/`` in a fleet)."""

    def __init__(self, index: int, dir: Path, up: FaultyLink, down: FaultyLink, trainer: GailTrainer,
                 store: DemoStore):
        self.index, self.dir, self.up, self.down = index, dir, up, down
        self.trainer, self.store = trainer, store
        self.pending: dict[tuple[int, int], Telemetry] = {}
        self.answered: set = set()
        self.last_train_t = -math.inf

    def ckpt_dir(self) -> Path:
        return self.dir / "ckpt"


class TwinProcess:
    def __init__(self, sc, transport: Any, clock: Any, state_dir: str | Path, lockstep: bool = True,
                 config: GAILConfig | None = None, seed: int = 0, min_demos: int = 8, min_epochs: int = 1,
                 epochs_per_train: int = 1, train_every_s: float = 600.0, checkpoint_every: int = 5,
                 max_epochs: int | None = None, warmup_epochs: int = 0, echo: Callable[[str], None] = print,
                 keys_: KeyRing | None = None,
                 on_physical: Callable[[bool, str], None] | None = None, seq_start: int | None = None,
                 pattern_window: int = 32, world_every: int = 8, coordinate: bool | str = True,
                 policy: str = "gail"):
        """``keys_``: the twin's KeyRing (default: the scenario's, :func:`physical.process.keyring`).
        ``on_physical(alive, instance)``: the physical process came or went (authenticated).
        ``seq_start``: the first actuation sequence number (default: above the persisted one and
        the wall clock in microseconds, so no receiver takes a restarted twin's for replays).
        ``pattern_window``: the predictor learns from the last that many flights;
        ``world_every``: the synthetic training worlds are made again from the learned pattern
        after that many more flights; ``coordinate``: in a fleet, ``"mirrored"`` (or True) decides
        for each DBS without what the others served (:meth:`taken`) and away from where another
        goes first (:meth:`claimed`); ``"planned"`` sends each DBS where the fleet's plan on the
        mirror sends it (:class:`twin.fleet.Planner`: weights inferred from each DBS's
        demonstrations, best response), its learner's policy deciding when the plan's next cluster
        is not in the mask; ``"none"`` (or False): each learner decides alone.  ``policy``:
        ``"gail"`` (the paper's: the imitated policy decides) or ``"planned"`` (the intent
        inferred from each DBS's demonstrations, the plan on the mirror's view at each decision:
        with one DBS its exact plan, :meth:`twin.fleet.Planner.solo_hop`; a fleet's is the
        ``"planned"`` coordination)."""
        mode = ("mirrored" if coordinate else "none") if isinstance(coordinate, bool) else coordinate
        if mode not in COORDINATION:
            raise ValueError(f"coordinate: {coordinate!r} is not one of {', '.join(COORDINATION)}")
        if policy not in POLICIES:
            raise ValueError(f"policy: {policy!r} is not one of {', '.join(POLICIES)}")
        if policy == "planned":
            mode = "planned"
        self.world_every, self.coordination = world_every, mode
        if sc.intent is not None:
            raise ValueError("the twin loads the scenario in the twin role: it never sees the intent")
        self.sc, self.transport, self.clock = sc, transport, clock
        self.fleet = sc.scenario.fleet
        self.state_dir = Path(state_dir)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        self.echo = echo
        self.min_demos, self.min_epochs = min_demos, min_epochs
        self.epochs_per_train, self.train_every_s = epochs_per_train, train_every_s
        self.checkpoint_every, self.max_epochs = checkpoint_every, max_epochs
        self.warmup_epochs = warmup_epochs
        ring = keys_ if keys_ is not None else keyring(sc, role="twin")
        limits = limits_of(sc)
        s = sc.scenario.seed
        mk = lambda name, d, i, sign: FaultyLink(name, d, link_spec(sc, name, d), clock,  # noqa: E731
                                                 rng_seed=s * 16 + i, transport=transport, endpoint="twin",
                                                 keys=ring, sign=sign, limits=limits)
        self.back = mk("backhaul", "up", 8, None)  # receiving side
        n = sc.fleet.size
        # each DBS's air link: telemetry and demonstrations up (received), actuations down (sent)
        airs = [(mk(keys.air_link(d, n), "up", 9 + 1000 * d, None), mk(keys.air_link(d, n), "down", 10 + 1000 * d,
                                                                       "twin")) for d in range(n)]
        self.air_up, self.air_down = airs[0]
        self.links = [self.back] + [l for pair in airs for l in pair]
        # the presence (token and hellos) starts last, once every subscription is in place
        self.control = ControlAgent(transport, self.fleet, self.links, endpoint="twin", clock=clock, alive=False,
                                    keyring=ring)
        self.mirror = Mirror(sc, pattern_window=pattern_window)
        self.planner = Planner(self.mirror.members, self.mirror.n_clusters)
        self._home: set = set()  # (flight, dbs) the twin sent home
        self.settle_s = 10.0  # a demonstration is encoded once its flight's archive has arrived
        self._demo_queue: list[tuple[float, Demonstration]] = []
        self._world_at = -1  # flights the predictor had when the training worlds were last made
        self.limits = limits
        from learning.vec_env import Perception as Seen

        self.learners: list[Learner] = []
        for d, (up, down) in enumerate(airs):
            ld = self.state_dir if n == 1 else self.state_dir / f"dbs{d}"
            ld.mkdir(parents=True, exist_ok=True)
            # trained as it flies: on what the backhaul brings (and, once learned, the forecast)
            trainer = GailTrainer(sc, config or GAILConfig(), seed=seed + 7919 * d,
                                  perception=Seen.through(sc, link_spec(sc, "backhaul", "up")), dbs=d)
            self.learners.append(Learner(d, ld, up, down, trainer,
                                         DemoStore(ld / "demos.bin", check=self._record_ok(d), warn=echo)))
        self.counters = Counter()
        # (flight, dbs) -> (cluster, arrival, step) of the twin's last actuation, until the DBS's next telemetry
        self._heading: dict[tuple[int, int], tuple[int, float, int]] = {}
        # (flight, dbs) -> {step: its state at that decision}, from its telemetry; and {step: the
        # (cluster, user) requests the twin reckons it served on the visit that telemetry reported}
        self._seen: dict[tuple[int, int], dict] = {}
        self._forgot_before = -math.inf
        self._served: dict[tuple[int, int], dict] = {}
        self._origin: dict[int, float] = {}  # flight -> its flight-local 0 on the clock (from its reports)
        self._lock = threading.Lock()
        self._train_lock = threading.Lock()
        self._last_demo_t = -math.inf
        self.quiet_s = 10.0
        self._metrics_fh = None
        self._restore()
        # above any number an earlier twin used (persisted), and time-based for a lost state
        self.stamp = Stamper("twin", clock, start=seq_start if seq_start is not None
                             else max(self._read_seq() + 1, time.time_ns() // 1000))
        self.back.subscribe(keys.backhaul(self.fleet, "*"), self._on_report, accept=("physical",))
        for L in self.learners:  # each DBS's telemetry and demonstrations on its own link only
            L.up.subscribe(keys.telemetry(self.fleet, L.index), self._on_telemetry(L), accept=("physical",),
                           rule=own_dbs(L.index))
            L.up.subscribe(keys.demo(self.fleet, L.index), self._on_demo(L), accept=("physical",),
                           rule=own_dbs(L.index))
        self.follower = None
        self._stop = threading.Event()
        self.mismatch: str | None = None
        self._run_stop: threading.Event | None = None
        if not lockstep and hasattr(clock, "align"):
            self.control.add_gate("clock", follow_time(transport, self.fleet, clock, ring, peer="physical",
                                                       on_lockstep=self._on_lockstep_tick))
        if lockstep:
            self.follower = LockstepFollower(transport, self.fleet, clock,
                                             out_links={link_id(L.down): L.down for L in self.learners},
                                             in_links={link_id(l): l for l in [self.back] + [L.up for L in
                                                                                             self.learners]},
                                             on_step=self.step, endpoint="twin", keyring=ring, role="twin",
                                             peer="physical", on_rejoin=self._on_rejoin)
            self.control.add_gate("clock", self.follower.gate)
        self._thread = None
        self.presence = Presence(transport, self.fleet, "twin", "physical", clock,
                                 "lockstep" if lockstep else "realtime", ring, on_change=on_physical,
                                 on_mismatch=self._on_mismatch)
        self.control.add_gate("hello", self.presence.gate)
        self.presence.start()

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
    def _pending(self) -> dict:
        return self.learners[0].pending

    def _say(self, L: Learner, text: str) -> None:
        self.echo(f"twin: {text}" if len(self.learners) == 1 else f"twin: DBS {L.index}: {text}")

    def _record_ok(self, d: int) -> Callable[[dict], bool]:
        """A stored record is sound if it is a demonstration of DBS d this scenario's twin could
        have accepted (the same checks as on the wire)."""
        def ok(rec: dict) -> bool:
            Demonstration(dbs=rec["dbs"], flight=rec["flight"], world_seed=rec["world_seed"], nodes=rec["actions"],
                          observations=rec["obs"], actions=rec["actions"], masks=rec["masks"]).validate(self.limits)
            if rec["dbs"] != d:
                raise ValueError(f"a demonstration of DBS {rec['dbs']} in DBS {d}'s store")
            return True

        return ok

    # ------------------------------------------------------------------ persistence
    def _ckpt_dir(self) -> Path:
        return self.learners[0].ckpt_dir()

    def _restore(self) -> None:
        cks = [self._restore_one(L) for L in self.learners]
        ck = cks[0]
        if ck is not None and (ck / "pattern.json").exists():  # what the predictor had learned, and the worlds
            try:                                               # it trained in (the mirror is the fleet's)
                st = json.loads((ck / "pattern.json").read_text())
                self.mirror.learner.load_state(st)
                self.mirror.learned = {int(f) for f in st.get("learned", [])}
            except (ValueError, KeyError, TypeError) as e:
                self.echo(f"twin: {ck / 'pattern.json'}: not restored ({e})")
            self._world_at = -1
            self._update_world()

    def _restore_one(self, L: Learner) -> Path | None:
        """Reload DBS L's checkpoint and stored demonstrations; -> the checkpoint used (or None)."""
        ck = L.ckpt_dir()
        if not (ck / "checkpoint.pt").exists() and (L.dir / "ckpt.old" / "checkpoint.pt").exists():
            ck = L.dir / "ckpt.old"
        n_ck = 0
        found = (ck / "checkpoint.pt").exists()
        if found:
            L.trainer.load(ck)
            n_ck = len(L.trainer.demos)
            self._say(L, f"restored checkpoint at epoch {L.trainer.epoch} ({n_ck} demonstrations in it)")
        recs = L.store.records
        if len(recs) > n_ck:
            L.trainer.add_demonstrations([record_demo(r) for r in recs[n_ck:]])
        self._say(L, f"{len(recs)} stored demonstrations reloaded")
        return ck if found else None

    def _read_seq(self) -> int:
        try:
            return int((self.state_dir / "seq").read_text().strip() or 0)
        except (FileNotFoundError, ValueError):
            return 0

    def _write_seq(self, seq: int) -> None:
        p = self.state_dir / "seq.tmp"
        with open(p, "w") as fh:
            fh.write(str(seq))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(p, self.state_dir / "seq")

    def checkpoint(self, L: Learner | None = None) -> None:
        """Checkpoint DBS L's learner (default: every one)."""
        if L is None:
            for L in self.learners:
                self.checkpoint(L)
            return
        new, cur, old = L.dir / "ckpt.new", L.ckpt_dir(), L.dir / "ckpt.old"
        shutil.rmtree(new, ignore_errors=True)
        L.trainer.save(new)
        L.trainer.export_torchscript(new / "policy.pt")
        (new / "pattern.json").write_text(json.dumps({**self.mirror.learner.state(),
                                                      "learned": sorted(self.mirror.learned)}))
        shutil.rmtree(old, ignore_errors=True)
        if cur.exists():
            os.replace(cur, old)
        os.replace(new, cur)
        shutil.rmtree(old, ignore_errors=True)

    # ------------------------------------------------------------------ receiving
    def _on_report(self, key: str, msg: Any) -> None:
        if isinstance(msg, WindReport):
            self.mirror.on_wind(msg)
        elif isinstance(msg, RequestReport):
            self.mirror.on_requests(msg)
        if isinstance(msg, (WindReport, RequestReport)):  # its scenario time less its flight-local time
            with self._lock:
                self._origin[msg.flight] = float(msg.t) - float(msg.t_local)

    def _on_telemetry(self, L: Learner) -> Callable[[str, Any], None]:
        def on(key: str, msg: Any) -> None:
            if not isinstance(msg, Telemetry):
                return
            self._forget_fleet_before(msg.flight - 1)
            state = self.mirror.predicted_state(msg)
            with self._lock:
                L.pending[(msg.flight, msg.step)] = msg
                # where DBS L is, at which decision (kept by step: a late, older telemetry is put in
                # its place); it has reached its last heading or decided otherwise: forget the heading
                self._seen.setdefault((msg.flight, L.index), {})[msg.step] = state
                head = self._heading.get((msg.flight, L.index))
                if head is not None and msg.step > head[2]:
                    del self._heading[(msg.flight, L.index)]
                self.counters["telemetry"] += 1

        return on

    def _on_demo(self, L: Learner) -> Callable[[str, Any], None]:
        def on(key: str, msg: Any) -> None:
            if not isinstance(msg, Demonstration):
                return
            with self._lock:  # encoded once the flight's archive has arrived (see encode_demos)
                self._demo_queue.append((float(msg.t), msg))

        return on

    def encode_demos(self, now: float, force: bool = False) -> int:
        """Encode the queued demonstrations whose flight's reports have had ``settle_s`` to
        arrive: the predictor first learns every one of their flights, then each decision is
        encoded in the mirror's view (:meth:`Mirror.encode_demo`), stored and trained on; the
        training worlds follow the learned pattern.  Returns how many were added."""
        with self._lock:
            ripe = [force or now - t >= self.settle_s for t, _ in self._demo_queue]
            due = [m for (t, m), r in zip(self._demo_queue, ripe) if r]
            self._demo_queue = [q for q, r in zip(self._demo_queue, ripe) if not r]
        if not due:
            return 0
        for msg in due:
            self.mirror.learn_flight(msg.flight)
        self._update_world()
        added = 0
        for msg in due:
            L = self.learners[msg.dbs]
            if len(msg.times) != len(msg.actions):  # a DBS that does not say its states: its own encoding
                obs, masks = None, None
            else:
                obs, masks = self.mirror.encode_demo(msg.flight, msg.actions, msg.times, msg.energies, msg.served,
                                                     dbs=msg.dbs)
            rec = demo_record(msg, obs, masks)
            try:
                demo = record_demo(rec)
            except ValueError:
                self.counters["bad_demos"] += 1
                continue
            if L.store.append(rec):
                L.trainer.add_demonstrations([demo])
                self.counters["demos"] += 1
                added += 1
                self._last_demo_t = max(self._last_demo_t, float(msg.t))  # sender's time: deterministic
        if added and self.coordination == "planned" and self.follower is None:
            self._fit_weights()  # realtime: here, not on the next decision's path (lockstep waits for it there)
        return added

    def _update_world(self) -> None:
        """Make the synthetic training worlds again from the learned pattern, the first time
        there is one and after ``world_every`` more flights (so a moved pattern is followed)."""
        from .mirror import training_world

        n = len(self.mirror.learner)
        world = training_world(self.sc, self.mirror.pattern)
        if world is None or (self._world_at >= 0 and n - self._world_at < self.world_every):
            return
        self._world_at = n
        for L in self.learners:
            L.trainer.set_world(*world)

    # ------------------------------------------------------------------ acting
    @property
    def ready(self) -> bool:
        """Every DBS's learner has a policy to actuate with."""
        return all(L.trainer.epoch >= self.min_epochs for L in self.learners)

    def claimed(self, flight: int, d: int, arrive: np.ndarray, now: float = -math.inf) -> np.ndarray:
        """(C,) the clusters DBS d should leave to the others in ``flight``: the one the twin last
        sent another DBS to, if that DBS reaches it before d would (``arrive``: d's arrival time
        at each cluster) and after ``now`` (d's decision time: an arrival already past without
        its telemetry is not believed; the actuation may never have reached that DBS).  A
        heading is forgotten with the DBS's next telemetry.  What the others have already
        served is not claimed: it is taken out of d's state (:meth:`taken`).  Where the DBSs are
        and where they go is all it reads: no intent."""
        C = self.mirror.n_clusters
        out = np.zeros(C, bool)
        with self._lock:
            for o in range(len(self.learners)):
                head = self._heading.get((flight, o)) if o != d else None
                if head is not None and now <= head[1] < arrive[head[0]]:
                    out[head[0]] = True
        return out

    def taken(self, flight: int, d: int) -> set:
        """The (cluster, user) requests the fleet's DBSs other than d have served in ``flight``, as
        the twin reckons: each visit another DBS's telemetry reported (its arrival at a cluster)
        flown in the mirror from the decision its previous telemetry asked for
        (:meth:`twin.mirror.Mirror.visit`), without what the others had served (as far as
        reckoned).  A visit whose previous telemetry was lost is not counted (until it comes)."""
        out: set = set()
        for o in range(len(self.learners)):
            if o != d:
                out |= self._served_by(flight, o)
        return out

    def _served_by(self, flight: int, o: int) -> set:
        with self._lock:
            seen = dict(self._seen.get((flight, o), {}))
            done = self._served.setdefault((flight, o), {})
            others = set().union(*(v for (f, q), per in self._served.items() if f == flight and q != o
                                   for v in per.values()))
        for s in sorted(seen):
            node = int(seen[s].node[0])
            if s in done or (node > 0 and s - 1 not in seen):
                continue
            got = self.mirror.visit(flight, o, seen[s - 1], node - 1, others) if node > 0 else set()
            with self._lock:
                done[s] = got
        with self._lock:
            return set().union(*done.values())

    def flown(self, flight: int, o: int, upto: int | None = None) -> tuple:
        """The clusters (0-based) DBS o has visited in ``flight``, in order, as its telemetry says
        (the telemetry of step s reports its s-th visit; a visit whose telemetry was lost takes its
        place from a later telemetry's visited set), then the one the twin sent it to at its last
        telemetry, if no later one came.  ``upto``: as its telemetry up to that step says."""
        with self._lock:
            seen = {s: st for s, st in self._seen.get((flight, o), {}).items() if upto is None or s <= upto}
            head = self._heading.get((flight, o))
        if not seen:
            return ()
        last = max(seen)
        slots: list = [None] * last
        for s, st in seen.items():
            if s >= 1 and int(st.node[0]) >= 1:
                slots[s - 1] = int(st.node[0]) - 1
        missing = [int(k) for k in np.flatnonzero(seen[last].visited[0]) if int(k) not in slots]
        order: list[int] = []
        for k in slots:
            k = missing.pop(0) if k is None and missing else k
            if k is not None and k not in order:
                order.append(k)
        order += [k for k in missing if k not in order]
        if head is not None and head[2] == last and head[0] not in order:
            order.append(head[0])
        return tuple(order)

    def _planned(self, flight: int, L: Learner, tel) -> int:
        """DBS L's next action in the fleet's plan on the mirror's view of the flight
        (:class:`twin.fleet.Planner`), from what each DBS has flown (:meth:`flown`, L's up to
        this telemetry); -1 before every DBS's learner has a demonstration to infer weights from
        (those it trains on: stored, or restored with its checkpoint).  Another DBS is done (its
        plan ends with what it has flown) if the twin sent it home, if no telemetry of this
        flight came from it (its link may be cut), or if the arrival the twin last sent it to and
        the wait for an answer there (``live.actuation_timeout_s``) are past with no telemetry
        since (it decided on its own, or its link is cut)."""
        from physical.core import Batch

        weights = self._fit_weights()
        if weights is None:
            return -1
        if len(self.learners) == 1:  # one DBS: its exact plan from the state it will decide in
            return self.planner.solo_hop(self.mirror.view(flight, dbs=L.index), weights[0],
                                         self.mirror.predicted_state(tel))
        view = Batch.stack([self.mirror.perception.view(flight, forecast=self.mirror.pattern)])
        now, grace = float(tel.t_decide), float(self.sc.live.actuation_timeout_s)
        with self._lock:
            done = []
            for M in self.learners:
                key = (flight, M.index)
                head = self._heading.get(key)
                done.append(M is not L and (key in self._home or not self._seen.get(key)
                                            or (head is not None and head[1] + grace < now)))
        flown = [self.flown(flight, M.index, upto=int(tel.step) if M is L else None) for M in self.learners]
        return self.planner.next_hop(view, flight, L.index, weights, flown, done,
                                     deadline=self._plan_deadline(flight, now))

    def _fit_weights(self) -> list | None:
        """Each DBS's inferred weights (:meth:`twin.fleet.Planner.weights`: fitted again only when
        its rule says so), or None before every learner has a demonstration.  With the realtime
        clock also called as demonstrations come in and when serving starts, so that a decision
        finds them fitted (lockstep fits at the decision only, as it always did)."""
        if not all(len(M.trainer.demos) for M in self.learners):
            return None
        return [self.planner.weights(M.index, M.trainer.training_demos(), len(M.trainer.demos))
                for M in self.learners]

    def _plan_deadline(self, flight: int, t_decide: float) -> float | None:
        """When the plan of a decision the DBS begins waiting for at flight-local time ``t_decide``
        must be done (a ``time.monotonic()`` instant): never with the lockstep clock (it waits);
        with the realtime one, once :data:`PLAN_SHARE` of the actuation timeout has passed since
        then (the rest is the link's and the margin), so that a fleet's plan does not make the DBS
        give up on the twin; when that is past already (several DBSs decided at once) only the
        DBS's own best response is made.  The flight's origin on the clock comes from its reports
        (scenario time less flight-local time); before one has come, the share counts from now."""
        if self.follower is not None or not hasattr(self.clock, "wall_seconds"):
            return None
        share = PLAN_SHARE * float(self.sc.live.actuation_timeout_s)
        with self._lock:
            origin = self._origin.get(flight)
        left = share if origin is None else origin + t_decide + share - self.clock.now()
        return time.monotonic() + self.clock.wall_seconds(min(max(left, 0.0), share))

    def _forget_fleet_before(self, flight: int) -> None:
        """Drop where the DBSs were and went in flights before ``flight``, and which of their
        decisions were answered (once per new flight: it is called at every telemetry and
        decision)."""
        with self._lock:
            if flight <= self._forgot_before:
                return
            self._forgot_before = flight
            for table in (self._heading, self._seen, self._served):
                for key in [k for k in table if k[0] < flight]:
                    del table[key]
            self._home = {k for k in self._home if k[0] >= flight}
            self._origin = {f: t for f, t in self._origin.items() if f >= flight}
            for L in self.learners:
                L.answered = {k for k in L.answered if k[0] >= flight}

    def actuate(self) -> int:
        """Answer every pending telemetry with an actuation once its DBS's learner has a policy
        (until then telemetry waits: the DBS may still be holding for an answer)."""
        sent = 0
        for L in self.learners:
            if L.trainer.epoch < self.min_epochs:
                continue
            with self._lock:
                pending = sorted(L.pending.items())
                L.pending.clear()
            for (flight, step), tel in pending:
                if (flight, step) in L.answered:
                    continue
                self.mirror.forget_before(flight - 1)  # the last flight's demonstration may still be queued
                self._forget_fleet_before(flight - 1)
                fleet = self.coordination != "none" and len(self.learners) > 1
                obs, mask, perceived_t, tg = self.mirror.decision(tel, self.taken(flight, L.index) if fleet else None)
                if fleet and self.coordination == "mirrored":
                    mask[0, 1:] &= ~self.claimed(flight, L.index, tg.arrive[0], float(tel.t_decide))
                a = self._planned(flight, L, tel) if self.coordination == "planned" else -1
                if not 0 <= a < mask.shape[1] or not mask[0, a]:
                    a = int(L.trainer.policy_act(obs, mask)[0])
                    self.counters["policy_decisions"] += 1
                else:
                    self.counters["planned_decisions"] += 1
                with self._lock:  # a later telemetry already here: this answer comes too late to count
                    later = any(s > step for s in self._seen.get((flight, L.index), {}))
                    if a > 0:
                        if not later:
                            self._heading[(flight, L.index)] = (a - 1, float(tg.arrive[0, a - 1]), step)
                        self._home.discard((flight, L.index))  # a home answer that never arrived
                    elif not later:
                        self._heading.pop((flight, L.index), None)
                        self._home.add((flight, L.index))
                msg = self.stamp(Actuation(dbs=tel.dbs, flight=flight, step=step, next_node=a,
                                           perception_t=float(perceived_t) if math.isfinite(perceived_t) else 0.0))
                self._write_seq(msg.seq)
                L.down.send(keys.actuation(self.fleet, tel.dbs), msg)
                L.answered.add((flight, step))
                sent += 1
        self.counters["actuations"] += sent
        return sent

    # ------------------------------------------------------------------ training
    def train(self, epochs: int, L: Learner | None = None) -> None:
        """Train DBS L's learner ``epochs`` epochs (default: every DBS's, in turn)."""
        for L in [L] if L is not None else self.learners:
            with self._train_lock:
                for _ in range(epochs):
                    if len(L.trainer.demos) < self.min_demos:
                        break
                    if self.max_epochs is not None and L.trainer.epoch >= self.max_epochs:
                        break
                    t0 = time.monotonic()
                    m = L.trainer.train_epoch()
                    self._log_metrics(L, m, time.monotonic() - t0)
                    if L.trainer.epoch % self.checkpoint_every == 0:
                        self.checkpoint(L)

    def _log_metrics(self, L: Learner, m: dict, wall: float) -> None:
        path = L.dir / "metrics.csv"
        new = not path.exists()
        with open(path, "a", newline="") as fh:
            w = csv.writer(fh)
            cols = ["epoch", "demos", "expert_agreement", "disc_acc", "disc_reward", "episode_length", "wall_s"]
            if new:
                w.writerow(cols)
            w.writerow([m.get("epoch"), len(L.trainer.demos), f"{m.get('expert_agreement', float('nan')):.4f}",
                        f"{m.get('disc_acc', float('nan')):.4f}", f"{m.get('disc_reward', float('nan')):.4f}",
                        f"{m.get('episode_length', float('nan')):.3f}", f"{wall:.3f}"])
        self._say(L, f"epoch {m.get('epoch')} demos {len(L.trainer.demos)} expert agreement "
                  f"{m.get('expert_agreement', float('nan')):.3f} discriminator accuracy "
                  f"{m.get('disc_acc', float('nan')):.3f} ({wall:.1f} s)")

    def step(self, t: float) -> None:
        """One lockstep step at scenario time t: train if due, then actuate.

        Training is due every ``train_every_s``; the first time enough demonstrations are
        there, and none arrived for ``quiet_s`` scenario seconds (a batch of historical flights
        is in), it runs up to ``warmup_epochs`` at once.  Demonstrations are encoded first."""
        self.encode_demos(t)
        for L in self.learners:
            tr = L.trainer
            if len(tr.demos) >= self.min_demos and tr.epoch < self.warmup_epochs and t - self._last_demo_t >= self.quiet_s:
                L.last_train_t = t
                self.train(self.warmup_epochs - tr.epoch, L)
            elif t - L.last_train_t >= self.train_every_s and len(tr.demos) >= self.min_demos:
                L.last_train_t = t
                self.train(self.epochs_per_train, L)
        self.actuate()

    # ------------------------------------------------------------------ running
    def run(self, stop: threading.Event | None = None, idle_exit_s: float | None = None) -> None:
        """Serve until ``stop`` is set (or, with ``idle_exit_s``, no tick came for that long)."""
        stop = stop or self._stop
        self._run_stop = stop
        if self.mismatch is not None:
            stop.set()
        if self.coordination == "planned" and self.follower is None:
            self._fit_weights()  # realtime: the restored demonstrations' weights, before the first decision
        last = time.monotonic()
        if self.follower is None:
            self._thread = threading.Thread(target=self._train_forever, args=(stop,), daemon=True)
            self._thread.start()
        while not stop.is_set():
            if self.follower is not None:
                if self.follower.run_once(0.1):
                    last = time.monotonic()
                elif idle_exit_s is not None and time.monotonic() - last > idle_exit_s:
                    break
            else:
                self.actuate()  # a DBS waiting for an answer first; then what came in to learn from
                if not self.encode_demos(self.clock.now()):
                    time.sleep(0.02)
        if self._thread is not None:
            self._thread.join(timeout=60)

    def _train_forever(self, stop: threading.Event) -> None:
        while not stop.is_set():
            due = [L for L in self.learners if len(L.trainer.demos) >= self.min_demos and (
                self.max_epochs is None or L.trainer.epoch < self.max_epochs)]
            for L in due:
                self.train(1, L)
            if not due:
                stop.wait(0.2)

    def refusals(self) -> dict:
        """Every payload this process refused, by gate and cause (links, control, clock, hello)."""
        out = {link_id(l): l.gate.rejected() for l in self.links}
        out.update({name: g["rejected"] for name, g in self.control.plane_stats().items()})
        return out

    def close(self) -> None:
        self.presence.close()
        if self.follower is not None:
            self.follower.close()
        self.control.close()
        for l in self.links:
            l.close()
        for L in self.learners:
            L.store.close()
