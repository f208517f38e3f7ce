"""Run the live system inside one Python process, for experiments.

:func:`run_live` starts two real zenoh sessions on a free loopback port (the physical side
as router, the twin as peer, multicast scouting off), one :class:`~bridge.clock.ManualClock`
each, the twin's ``run(stop)`` in a thread and the physical ``run()`` in the calling thread,
in the lockstep barrier: every sensor report, telemetry, demonstration and actuation still
crosses zenoh and the scenario's faulty links.  Without a twin the DBS flies on its onboard
controller, fed only by what the ``sensing`` link delivers.

The methods it flies are :data:`experiments.methods.METHODS` (their table is there).

Link settings are written as a small scenario file that ``extends`` the base scenario (so a
run directory holds exactly what was flown).  The HMAC key comes from ``DRONETWIN_KEY``; it is
set to a fresh random key when absent.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from twin import options as twin_options

from .methods import METHODS, sensing_tables
from .output import UsageError, did_work, ensure_key, free_port, log, progress_bar, write_json


# ---------------------------------------------------------------------------- scenario files
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def write_scenario(path: Path, base: str | Path, tables: dict[str, dict], events: list[dict] | None = None) -> Path:
    """A scenario file that extends ``base`` and overrides ``tables`` (e.g. ``{"links.sensing":
    {"delay": 0.0}}``); ``events`` (if given) replace the base's ``[[events]]``."""
    base = Path(base).resolve()
    lines = ["[scenario]", f"extends = {json.dumps(str(base))}"]
    for k, v in tables.get("scenario", {}).items():
        lines.append(f"{k} = {_toml_value(v)}")
    for name, vals in tables.items():
        if name == "scenario":
            continue
        lines += ["", f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in vals.items()]
    for ev in events or []:
        lines += ["", "[[events]]"] + [f"{k} = {_toml_value(v)}" for k, v in ev.items()]
    text = "\n".join(lines) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        if path.read_text() == text:
            return path
    except OSError:
        pass
    # atomically: the workers of a run write and read the same scenario files at once, and a
    # reader that saw a half-written one took a cached model for another request's
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------- the live run
@dataclass
class TwinOptions(twin_options.TwinOptions):
    """How the twin is run in a live experiment: the twin's own options
    (:class:`twin.options.TwinOptions`, their defaults) with the experiments' choices laid over
    them, and the checkpoints it starts from."""

    warmup_epochs: int = 60
    train_every_s: float = 1e9  # after warmup: no further training (a fixed policy per run)
    checkpoint_every: int = 10**9
    restore_from: Path | None = None  # a trainer checkpoint directory copied to STATE/ckpt
    restore_fleet: Path | None = None  # a fleet twin's state directory: its dbs<d>/ckpt copied, one per DBS flown


@dataclass
class LiveResult:
    summaries: list[dict]
    wall_s: float
    twin_epochs: int = 0
    twin_demos: int = 0
    actuations: int = 0
    out: Path | None = None
    extra: dict = field(default_factory=dict)

    @property
    def utilities(self) -> np.ndarray:
        return np.array([s["utility"] for s in self.summaries], dtype=float)

    @property
    def world_seeds(self) -> list[int]:
        return [int(s["world_seed"]) for s in self.summaries]


def _twin_state(state: Path, twin: TwinOptions, sc_phys) -> Path:
    """The live twin's state directory, with the checkpoints it starts from copied in
    (``restore_from``; ``restore_fleet``: each DBS's learner, from a fleet at least as large)."""
    if twin.restore_from is not None:
        shutil.copytree(twin.restore_from, state / "ckpt")
    if twin.restore_fleet is not None:
        n = sc_phys.fleet.size
        for d in range(n):
            shutil.copytree(Path(twin.restore_fleet) / f"dbs{d}" / "ckpt", state / (f"dbs{d}" if n > 1 else "") / "ckpt")
    return state


def _epochs_bar(tw, twin: TwinOptions):
    """A progress bar of every learner's training epochs (one per DBS) when the twin trains a
    warm-up, counted as each epoch ends; None otherwise."""
    if not (twin.warmup_epochs > 0 and twin.max_epochs):
        return None
    bar = progress_bar(total=twin.max_epochs * len(tw.learners), desc="twin GAIL", unit="epoch")
    for L in tw.learners:
        def counted(train_epoch=L.trainer.train_epoch):
            m = train_epoch()
            bar.update()
            return m

        L.trainer.train_epoch = counted
    return bar


def _twin_done(res: LiveResult, tw, checkpoint: bool) -> None:
    """The twin's counts into ``res`` (a fleet's: its least trained learner's), its checkpoint if
    asked for and trained, and the twin closed."""
    res.twin_epochs = min(L.trainer.epoch for L in tw.learners)
    res.twin_demos = min(len(L.trainer.demos) for L in tw.learners)
    res.actuations = tw.counters["actuations"]
    if checkpoint and res.twin_epochs > 0:
        tw.checkpoint()
    tw.close()


def run_live(scenario: str | Path, out_dir: str | Path, flights: int, onboard=None, twin: TwinOptions | None = None,
             historical: int = 0, quiet: bool = True, on_twin: Callable[[Any], None] | None = None,
             checkpoint: bool = False, desc: str = "flights") -> LiveResult:
    """Fly ``flights`` flights of ``scenario`` through zenoh and the faulty links in lockstep.

    ``onboard``: a TorchScript policy path, a callable, or None (greedy); a fleet: one for
    every DBS, or a list with one per DBS.  ``twin``: run the
    twin (GAIL from the demonstrations that arrive over ``air``) or not.  ``historical``:
    expert flights the DBS publishes before flying.  ``out_dir/physical`` and ``out_dir/twin`` are
    replaced.  ``on_twin(twin_process)`` runs once the twin is built, before it serves (the
    experiments use it to score the twin's policy during training).  ``checkpoint``: write the
    twin's checkpoint (``out_dir/twin/ckpt``) at the end.  ``desc`` names the progress bar of the
    flights (the twin's training epochs get one too).  Returns the flight summaries."""
    from bridge.clock import ManualClock
    from bridge.keys import liveliness
    from bridge.lockstep import watch_liveliness
    from bridge.transport import ZenohTransport, zenoh_config
    from physical.process import PhysicalProcess
    from physical.scenario import load

    ensure_key()
    did_work()
    out = Path(out_dir)
    for sub in ("physical", "twin"):
        shutil.rmtree(out / sub, ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    sc_phys = load(scenario, role="physical")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    echo = (lambda s: None) if quiet else (lambda s: log(s))
    flown = progress_bar(total=flights, desc=desc, unit="flight")

    def phys_echo(s: str) -> None:  # the DBS reports every finished flight: one step of the bar
        if s.startswith("physical: flight "):
            flown.update()
        echo(s)

    trained = None
    t0 = time.monotonic()
    tp = ZenohTransport(zenoh_config(listen=[ep], mode="router"), name="physical")
    tt = None
    phys = tw = th = None
    stop = threading.Event()
    alive = threading.Event()
    res = LiveResult([], 0.0, out=out)
    try:
        if twin is not None:
            from twin.process import TwinProcess

            watch_liveliness(tp, liveliness(sc_phys.scenario.fleet, "twin"),
                             lambda k, a: alive.set() if a else alive.clear())
            tt = ZenohTransport(zenoh_config(connect=[ep], mode="peer"), name="twin")
            tw = TwinProcess(load(scenario, role="twin"), tt, ManualClock(), _twin_state(out / "twin", twin, sc_phys),
                             lockstep=True, options=twin, echo=echo)
            if on_twin is not None:
                on_twin(tw)
            trained = _epochs_bar(tw, twin)
            th = threading.Thread(target=tw.run, args=(stop,), name="twin", daemon=True)
            th.start()
            if not alive.wait(30):
                raise RuntimeError("the twin's liveliness token never arrived")
        phys = PhysicalProcess(sc_phys, tp, ManualClock(), out / "physical", onboard=onboard, lockstep=True,
                               twin_present=alive.is_set, flights=flights, historical=historical, echo=phys_echo)
        res.summaries = phys.run()
    finally:
        stop.set()
        if th is not None:
            th.join(120)
        flown.close()
        if trained is not None:
            trained.close()
        if tw is not None:
            _twin_done(res, tw, checkpoint)
        if phys is not None:
            phys.close()
        if tt is not None:
            tt.close()
        tp.close()
    res.wall_s = time.monotonic() - t0
    return res


def brute_force(scenario: str | Path, flights: int) -> tuple[np.ndarray, list[int]]:
    """Exact planner utilities (perfect knowledge, true intent) on the live flights' world seeds."""
    from physical.core import Batch
    from physical.planner import solve
    from physical.scenario import load
    from physical.world import View, make_world

    sc = load(scenario, role="physical")
    base = sc.scenario.seed + sc.live.world_seed_offset
    seeds = [base + i for i in range(flights)]
    w = np.asarray(sc.intent.weights, float)
    return np.array([solve(Batch.stack([View.truth(make_world(sc, s))]), w).utility
                     for s in progress_bar(seeds, desc="brute force", unit="world")]), seeds


def brute_force_plans(scenario: str | Path, seeds: list[int]) -> list[list[int]]:
    """The planner's cluster sequences (0-based clusters) for the given world seeds."""
    from physical.core import Batch
    from physical.planner import solve
    from physical.scenario import load
    from physical.world import View, make_world

    sc = load(scenario, role="physical")
    w = np.asarray(sc.intent.weights, float)
    return [list(solve(Batch.stack([View.truth(make_world(sc, s))]), w).sequence) for s in seeds]


def run_method(method: str, base_scenario: str | Path, out_dir: Path, flights: int, ppo_policy: str | None = None,
               twin: TwinOptions | None = None, historical: int = 0, delay: float | None = None,
               noise: float | None = None, extra_tables: dict | None = None, events: list | None = None) -> dict:
    """One method on ``flights`` live flights of ``base_scenario``; returns a dict with
    ``utilities``, ``world_seeds``, ``wall_s`` and the run's counters.

    Resumable: the result is written to ``out_dir/result.json`` with the request that made it
    (method, flights, base scenario text, policy, twin checkpoint, link settings, events).  A
    later call with the same request returns it without flying again, so an interrupted
    ``experiments`` run picks up where it stopped; any other request (or no result) clears
    ``out_dir`` and flies afresh."""
    if method not in METHODS:
        raise UsageError(f"unknown method {method!r} (one of {', '.join(METHODS)})")
    out_dir = Path(out_dir)
    request = json.loads(json.dumps({
        "method": method, "flights": int(flights), "scenario": Path(base_scenario).read_text(),
        "ppo_policy": None if ppo_policy is None else str(ppo_policy),
        "twin": None if twin is None else repr(twin), "historical": int(historical), "delay": delay,
        "noise": noise, "extra_tables": extra_tables, "events": events,
        "inputs": [_stamp(ppo_policy), _stamp(None if twin is None or twin.restore_from is None
                                              else Path(twin.restore_from) / "checkpoint.pt")]
        + ([_stamp(sorted(str(p) for p in Path(twin.restore_fleet).glob("dbs*/ckpt/checkpoint.pt")))]
           if twin is not None and twin.restore_fleet is not None else [])}, default=str))
    cache = out_dir / "result.json"
    if cache.is_file():
        try:
            saved = json.loads(cache.read_text())
        except ValueError:
            saved = {}
        if saved.get("request") == request:
            res = saved["result"]
            res["utilities"] = np.asarray(res["utilities"], dtype=float)
            return res
    if out_dir.exists():
        shutil.rmtree(out_dir)
    res = _run_method(method, base_scenario, out_dir, flights, ppo_policy, twin, historical, delay, noise,
                      extra_tables, events)
    write_json(cache, {"request": request, "result": res}, default=_jsonable)
    return res


def _stamp(path) -> list | None:
    """(size, mtime) of an input file, so a retrained model at the same path is a new request
    (of each, for a list of files)."""
    if isinstance(path, (list, tuple)):
        return [_stamp(p) for p in path]
    if path is None or not Path(path).is_file():
        return None
    st = Path(path).stat()
    return [st.st_size, st.st_mtime_ns]


def _jsonable(o):
    return o.tolist() if hasattr(o, "tolist") else str(o)


def _run_method(method, base_scenario, out_dir: Path, flights, ppo_policy, twin, historical, delay, noise,
                extra_tables, events) -> dict:
    from physical.scenario import load

    did_work()
    if method == "brute_force":
        tables = dict(extra_tables or {})
        path = write_scenario(out_dir / "scenario.toml", base_scenario, tables, events) if (tables or events) \
            else Path(base_scenario)
        t0 = time.monotonic()
        u, seeds = brute_force(path, flights)
        return {"method": method, "utilities": u, "world_seeds": seeds, "wall_s": time.monotonic() - t0,
                "twin_decisions": 0, "onboard_decisions": 0}
    sc = load(base_scenario, role="physical")
    own = sensing_tables(sc, method, delay, noise)
    tables = {**own, **(extra_tables or {})}
    for name in own.keys() & (extra_tables or {}).keys():  # the run's keys laid over the method's
        tables[name] = {**own[name], **extra_tables[name]}
    path = write_scenario(out_dir / "scenario.toml", base_scenario, tables, events)
    kind = METHODS[method].twin
    if kind is not None and twin is None:
        raise UsageError(f"the {method} method needs twin options")
    if kind is not None:
        twin = dataclasses.replace(twin, policy=kind)
    r = run_live(path, out_dir, flights, onboard=ppo_policy, twin=twin if kind else None,
                 historical=historical if kind else 0, desc=method)
    return {"method": method, "utilities": r.utilities, "world_seeds": r.world_seeds, "wall_s": r.wall_s,
            "twin_decisions": sum(s["twin"] for s in r.summaries),
            "onboard_decisions": sum(s["onboard"] for s in r.summaries), "twin_epochs": r.twin_epochs,
            "twin_demos": r.twin_demos, "summaries": r.summaries}


