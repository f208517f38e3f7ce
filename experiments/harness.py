"""Run the live system inside one Python process, for experiments.

:func:`run_live` starts two real zenoh sessions on a free loopback port (the physical side
as router, the twin as peer, multicast scouting off), one :class:`~bridge.clock.ManualClock`
each, the twin's ``run(stop)`` in a thread and the physical ``run()`` in the calling thread,
in the lockstep barrier: every sensor report, telemetry, demonstration and actuation still
crosses zenoh and the scenario's faulty links.  Without a twin the DBS flies on its onboard
controller, fed only by what the ``sensing`` link delivers.

The methods (all on the same world seeds: flight i flies ``seed + live.world_seed_offset + i``),
the paper's first (Section IV's list, as the paper defines them), then ours beside them
(:data:`METHODS`, one :class:`Method` each):

=====================  ==========================================================================
``brute_force``        exact planner on the true world with the true intent (no link, computed
                       offline on the same seeds: perfect knowledge is what it stands for)
``ppo``                the paper's PPO: trained with the intent on the truth (its state s_k: every
                       request and the true wind), flown onboard on the truth (``live.onboard_view
                       = "truth"``, perfect knowledge through no link)
``ppo_erroneous``      that same trained policy, unchanged, deciding on the ``sensing`` link's
                       current reports with value noise (sigmas from the scenario's ``[perception]``)
``ppo_delayed``        that same trained policy, unchanged, deciding on the scenario's own
                       ``sensing`` link (its delay, its contact windows)
``proposed``           the twin in the loop: it learns GAIL from the DBS's demonstrations received
                       over ``air``, and the DBS follows its actuations (the DBS's onboard PPO, the
                       paper's, on its delayed ``sensing`` view only as the timeout fallback)
``ppo_current``        beyond the paper: a PPO trained and flown on a perfect *current* sensing link
                       (every report as it is made: the requests announced so far, the wind as
                       last reported)
``ppo_erroneous_own``  beyond: a PPO trained on the erroneous view and flown on it (train as you fly)
``ppo_delayed_own``    beyond: a PPO trained on the scenario's sensing link's view and flown on it
``proposed_planned``   beyond: the twin planning (``twin --policy planned``): the intent inferred
                       from the demonstrations, the exact plan on the mirror's view at each decision
=====================  ==========================================================================

Link settings are written as a small scenario file that ``extends`` the base scenario (so a
run directory holds exactly what was flown).  The HMAC key comes from ``DRONETWIN_KEY``; it is
set to a fresh random key when absent.
"""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from twin import options as twin_options

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Method:
    """One decision maker of the evaluation: what it flies and on what it decides."""

    label: str
    policy: str | None = None
    """The onboard PPO it flies: the perception (:func:`perception_of`) that PPO was trained on
    (the timeout fallback of the twin's methods); None: none (brute force)."""
    sensing: str | None = None
    """Its onboard view live: ``truth`` (perfect knowledge, no link), ``perfect`` (a sensing
    link with no delay and no noise), ``scenario`` (the scenario's own sensing link), ``noisy``
    (no delay, the scenario's value noise); None: not flown live (brute force)."""
    twin: str | None = None
    """The twin in the loop and its policy (``gail``: the paper's, ``planned``); None: no twin."""
    paper: bool = False
    """One of the paper's methods, as it defines them."""

    @property
    def view(self) -> str | None:
        """Its live onboard view as an offline perception (:func:`perception_of`)."""
        return {"truth": "truth", "perfect": "live", "scenario": "delayed", "noisy": "erroneous"}.get(self.sensing)


METHODS: dict[str, Method] = {
    "brute_force": Method("brute force", paper=True),
    "ppo": Method("PPO", "truth", "truth", paper=True),
    "ppo_erroneous": Method("PPO erroneous perception", "truth", "noisy", paper=True),
    "ppo_delayed": Method("PPO delayed perception", "truth", "scenario", paper=True),
    "proposed": Method("proposed (twin GAIL)", "truth", "scenario", "gail", paper=True),
    "ppo_current": Method("PPO, perfect current link", "live", "perfect"),
    "ppo_erroneous_own": Method("PPO erroneous, trained on its view", "erroneous", "noisy"),
    "ppo_delayed_own": Method("PPO delayed, trained on its view", "delayed", "scenario"),
    "proposed_planned": Method("twin planning on the inferred intent", "truth", "scenario", "planned"),
}
"""Every method, the paper's first (its Section IV list, as it defines them), then ours."""
PAPER_METHODS = tuple(m for m, d in METHODS.items() if d.paper)
ALL_METHODS = tuple(METHODS)
LABELS = {m: d.label for m, d in METHODS.items()}
TWIN_METHODS = tuple(m for m, d in METHODS.items() if d.twin)
SWEEP_METHODS = tuple(m for m in METHODS if m != "proposed_planned")
"""The methods of the sweeps of Figs. 6 and 8 (the planning twin has its rows in Figs. 1, 3, 5
and the regime map)."""


class UsageError(Exception):
    """Bad input to an experiment (one line, exit 2)."""


def log(msg: str) -> None:
    line = f"[{time.strftime('%H:%M:%S')}] {msg}"
    tq = sys.modules.get("tqdm")
    if tq is not None and len(tq.tqdm._instances):  # a progress bar is on the terminal: print above it
        tq.tqdm.write(line, file=sys.stderr)
        sys.stderr.flush()
    else:
        print(line, file=sys.stderr, flush=True)


def progress_bar(iterable=None, total: int | None = None, desc: str = "", unit: str = "it", initial: int = 0):
    """A progress bar on stderr (count, rate, elapsed and time left) over ``iterable`` or to be
    ``update``-d up to ``total``; it shows only when stderr is a terminal (tqdm's
    ``disable=None``) and is cleared when done: the log lines stay the record."""
    from tqdm import tqdm

    from .executor import NO_BARS_ENV

    off = True if os.environ.get(NO_BARS_ENV) else None  # in a sweep's worker: the sweep's bar is the progress
    return tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, file=sys.stderr, disable=off,
                dynamic_ncols=True, leave=False, mininterval=0.5)


WORK = {"done": 0}
"""How many pieces of work (a training run, a live run, an offline evaluation of many worlds)
this process has actually done rather than read back from a run directory: a figure that
did none was only re-read, so its wall time is not the time it takes (``experiments``)."""


def did_work() -> None:
    WORK["done"] += 1


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ensure_key() -> None:
    os.environ.setdefault("DRONETWIN_KEY", "hex:" + secrets.token_hex(32))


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


def sensing_tables(sc, method: str, delay: float | None = None, noise: float | None = None) -> dict:
    """The live onboard view of a method (:attr:`Method.sensing`) as scenario tables: the
    ``[links.sensing]`` override (``perfect``: no delay, always connected, no noise; ``noisy``:
    the same with the scenario's value noise, scaled by ``noise``, 1 = its ``[perception]``
    sigmas; ``scenario``: the scenario's own sensing link, its delay or ``delay``, and its
    contact windows), and ``live.onboard_view = "truth"`` for ``truth``."""
    p = sc.perception
    perfect = {"delay": 0.0, "contact_period": 0.0, "contact_window": 0.0}
    view = METHODS[method].sensing if method in METHODS else None
    live = {}
    if view == "truth":
        spec = dict(perfect)
        live = {"onboard_view": "truth"}
    elif view == "perfect":
        spec = dict(perfect)
    elif view == "noisy":
        k = 1.0 if noise is None else noise
        spec = {**perfect, "noise": {"wind_u": p.wind_noise_mps * k, "wind_v": p.wind_noise_mps * k,
                                     "request_times": p.request_time_noise_s * k}}
    elif view == "scenario":
        spec = {"delay": float(sc.sensing_delay_s if delay is None else delay)}
    else:
        raise UsageError(f"no live run for method {method!r}")
    if delay is not None:
        spec["delay"] = float(delay)
    return {"links.sensing": spec, **({"live": live} if live else {})}


def perception_of(sc, kind: str):
    """The offline perception a policy of ``kind`` sees (what the method's sensing link brings
    live): :meth:`learning.vec_env.Perception.named`."""
    from learning.vec_env import Perception

    try:
        return Perception.named(sc, kind)
    except ValueError as e:
        raise UsageError(str(e)) from None


def held_out_on(scenario: str | Path, seeds, policy: str | Path, perception=None) -> np.ndarray:
    """The utilities of a TorchScript policy flown offline (learning.evaluate) on the worlds
    ``seeds`` of a scenario, seen with ``perception`` (a ``learning.vec_env.Perception``): what
    the same policy scores on the worlds a live run flew, for the live vs held-out gap."""
    from learning.evaluate import evaluate_act
    from learning.vec_env import WorldPool
    from physical.policy_file import load_torchscript
    from physical.scenario import load

    sc = load(scenario, role="physical")
    pool = WorldPool(sc, [int(s) for s in seeds], perception, sc.intent.weights)
    return evaluate_act(load_torchscript(policy, sc.clusters.count), pool)


def twin_view(scenario: str | Path, ckpt_dir: str | Path):
    """The view a live twin restored from ``ckpt_dir`` decides on: the backhaul, and the
    forecast of the pattern its predictor had learned (twin.offline.OfflineTwin)."""
    from physical.scenario import load
    from twin.offline import OfflineTwin

    return OfflineTwin.from_checkpoint(load(scenario, role="physical"), load(scenario, role="twin"), ckpt_dir).view()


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
    import shutil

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
            state = out / "twin"
            if twin.restore_from is not None:
                shutil.copytree(twin.restore_from, state / "ckpt")
            if twin.restore_fleet is not None:  # each DBS's learner, from a fleet at least as large
                n = sc_phys.fleet.size
                for d in range(n):
                    shutil.copytree(Path(twin.restore_fleet) / f"dbs{d}" / "ckpt",
                                    state / (f"dbs{d}" if n > 1 else "") / "ckpt")
            tt = ZenohTransport(zenoh_config(connect=[ep], mode="peer"), name="twin")
            tw = TwinProcess(load(scenario, role="twin"), tt, ManualClock(), state, lockstep=True, options=twin,
                             echo=echo)
            if on_twin is not None:
                on_twin(tw)
            if twin.warmup_epochs > 0 and twin.max_epochs:  # every learner's epochs (one per DBS)
                trained = progress_bar(total=twin.max_epochs * len(tw.learners), desc="twin GAIL", unit="epoch")
                for L in tw.learners:
                    def counted(train_epoch=L.trainer.train_epoch):
                        m = train_epoch()
                        trained.update()
                        return m

                    L.trainer.train_epoch = counted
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
        if tw is not None:  # a fleet's: its least trained learner's
            res.twin_epochs = min(L.trainer.epoch for L in tw.learners)
            res.twin_demos = min(len(L.trainer.demos) for L in tw.learners)
            res.actuations = tw.counters["actuations"]
            if checkpoint and res.twin_epochs > 0:
                tw.checkpoint()
            tw.close()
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


def write_json(path: Path, obj, **dumps) -> None:
    """Write ``obj`` as JSON atomically (a temporary file beside it, then renamed): a reader
    never sees a torn file, and a crash leaves the old one or none."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, **dumps))
    os.replace(tmp, path)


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


# ---------------------------------------------------------------------------- offline training
@dataclass
class TrainSpec:
    epochs: int = 50
    steps_per_epoch: int = 4000
    train_worlds: int = 4096
    eval_every: int = 5
    eval_seeds: int = 200
    demos: int = 500


def train(algo: str, scenario: str | Path, out: Path, seed: int, spec: TrainSpec, progress: str = "",
          on_epoch: Callable[[Any, int], None] | None = None, perception: str = "truth", dbs: int = 0) -> dict:
    """Train PPO (with the intent) or GAIL (from planner demonstrations, twin role) with the
    learning package's trainers, deciding on ``perception`` (:func:`perception_of`: trained on
    the view it will fly on); evaluate on the held-out worlds, seen the same way, every
    ``eval_every`` epochs.  ``dbs``: PPO for DBS ``dbs`` of the scenario's fleet, alone.
    Writes ``curve.csv``, ``checkpoint.pt`` and ``policy.pt`` into ``out``.  Returns
    ``{"policy", "ckpt_dir", "curve": [(epoch, utility)], "wall_s"}``."""
    import csv

    from learning.evaluate import eval_pool, evaluate_act
    from learning.experts import expert_demos
    from learning.gail import GAILConfig, GailTrainer
    from learning.ppo import PPOConfig, PPOTrainer
    from physical.scenario import load

    did_work()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = load(scenario, role="physical")
    pcfg = dataclasses.replace(PPOConfig(), epochs=spec.epochs, steps_per_epoch=spec.steps_per_epoch,
                               train_worlds=spec.train_worlds)
    t0 = time.monotonic()
    seen = perception_of(sc, perception)
    if algo == "ppo":
        tr = PPOTrainer(sc, pcfg, seed=seed, perception=seen, dbs=dbs)
    elif algo == "gail":
        tr = GailTrainer(load(scenario, role="twin"), GAILConfig(ppo=pcfg), seed=seed)
        tr.add_demonstrations(expert_demos(sc, n=spec.demos))
    else:
        raise UsageError(f"unknown algorithm {algo!r}")
    pool = eval_pool(sc, spec.eval_seeds, seen, dbs=dbs if algo == "ppo" else 0)
    curve = [(0, float(evaluate_act(tr.policy_act, pool).mean()))]
    bar = progress_bar(total=spec.epochs, initial=tr.epoch, desc=f"{progress}{algo} seed {seed}", unit="epoch")
    while tr.epoch < spec.epochs:
        tr.train_epoch()
        bar.update()
        if on_epoch is not None:
            on_epoch(tr, tr.epoch)
        if tr.epoch % spec.eval_every == 0 or tr.epoch == spec.epochs:
            curve.append((tr.epoch, float(evaluate_act(tr.policy_act, pool).mean())))
            log(f"{progress}{algo} seed {seed}: epoch {tr.epoch}/{spec.epochs} held-out utility {curve[-1][1]:.4f}")
    bar.close()
    tr.save(out)
    tr.export_torchscript(out / "policy.pt")
    with open(out / "curve.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["epoch", "eval_utility"])
        w.writerows(curve)
    return {"policy": str(out / "policy.pt"), "ckpt_dir": str(out), "curve": curve, "wall_s": time.monotonic() - t0}


def epochs_to_converge(curve: list[tuple[int, float]], frac: float = 0.95) -> float:
    """Epoch at which the utility reaches ``frac`` of the curve's final plateau (the mean of its
    last three evaluations) for good: from the first evaluation at which it stays at least that
    high, interpolated linearly back to where the line from the evaluation before crosses the
    target (so the answer is not a multiple of the evaluation step)."""
    ep = np.array([c[0] for c in curve], float)
    u = np.array([c[1] for c in curve], float)
    target = frac * float(np.mean(u[-3:]))
    for i in range(len(u)):
        if np.all(u[i:] >= target):
            if i == 0:
                return float(ep[0])
            return float(ep[i - 1] + (target - u[i - 1]) / (u[i] - u[i - 1]) * (ep[i] - ep[i - 1]))
    return float(ep[-1])


# ---------------------------------------------------------------------------- statistics
def mean_ci(x, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and a t-based confidence interval (lo, hi); no interval (NaN) from a single value."""
    from scipy import stats

    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(x.mean())
    if len(x) < 2:
        return m, float("nan"), float("nan")
    h = float(stats.t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
    return m, m - h, m + h


def seed_ci(per_seed: list) -> tuple[float, float, float]:
    """Mean with a 95% interval: t across training seeds (the mean of each seed's flights) when
    there are at least 3 seeds, else t across the pooled flights."""
    per_seed = [np.asarray(x, float) for x in per_seed]
    if len(per_seed) >= 3:
        return mean_ci([x.mean() for x in per_seed])
    return mean_ci(np.concatenate(per_seed))


def seed_ratio(num_per_seed: list, den_per_seed: list) -> tuple[float, float, float]:
    """mean(num) / mean(den) on the same worlds with a 95% interval: t across training seeds
    (each seed's ratio of its flights' means) when there are at least 3 seeds, else the paired
    bootstrap over the pooled flights (:func:`paired_ratio`), as :func:`seed_ci` does for means."""
    num = [np.asarray(x, float) for x in num_per_seed]
    den = [np.asarray(x, float) for x in den_per_seed]
    if len(num) >= 3:
        return mean_ci([a.mean() / max(b.mean(), 1e-12) for a, b in zip(num, den)])
    return paired_ratio(np.concatenate(num), np.concatenate(den))


def bootstrap_ci(x, fn=np.mean, n: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    x = np.asarray(x, float)
    rng = np.random.default_rng(seed)
    if len(x) < 2:
        v = float(fn(x)) if len(x) else float("nan")
        return v, v, v
    bs = np.array([fn(x[rng.integers(0, len(x), len(x))]) for _ in range(n)])
    a = (1 - level) / 2
    return float(fn(x)), float(np.quantile(bs, a)), float(np.quantile(bs, 1 - a))


def paired_ratio(num, den, level: float = 0.95) -> tuple[float, float, float]:
    """mean(num) / mean(den) over flights flown on the same worlds, with a bootstrap interval
    resampling the flights (the pairs) together."""
    num, den = np.asarray(num, float), np.asarray(den, float)

    def ratio(i):
        i = i.astype(np.int64)
        return float(num[i].mean() / max(den[i].mean(), 1e-12))

    return bootstrap_ci(np.arange(len(num)), ratio, level=level)


def fmt_pct(x: float, sign: bool = False, unit: str = "%") -> str:
    """A fraction as a whole percentage (an int: one that rounds to 0 prints 0%, not -0%)."""
    if x != x:
        return "undefined"
    v = round(100 * x)
    return (f"{v:+d}" if sign and v else f"{v:d}") + unit


def fmt_ci(t: tuple[float, float, float], digits: int = 3) -> str:
    m, lo, hi = t
    if lo != lo:  # NaN: one value (mean_ci)
        return f"{m:.{digits}f} (one value: no interval)"
    return f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"
