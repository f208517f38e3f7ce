"""What the figure scripts share: run sizes, the run directory, trained models (cached per
run), and writing CSV / PNG / report sections.

Sizes: ``quick`` (the smoke test of the pipeline: one training seed, tiny models, a few flights
per point, about two minutes on two cores; its numbers mean nothing), ``medium`` (what fits an
hour on two cores) and ``full`` (the paper's sizes where the text gives them).  Every number
in a report is measured in that run; the report says which size produced it.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .executor import Executor
from .harness import TwinOptions, run_live, run_method
from .methods import ALL_METHODS, LABELS, METHODS
from .output import ROOT, UsageError, log, write_json
from .training import TrainSpec, train

PAPER = ROOT / "scenarios" / "paper.toml"
CLUSTERS10 = ROOT / "scenarios" / "clusters10.toml"
SHIFT = ROOT / "scenarios" / "shift_requests.toml"


@dataclass(frozen=True)
class ScenarioSet:
    """The scenarios a run's figures fly: the base (every figure but the cluster sweep), the
    2..10 cluster sweep's base, and the base after Fig. 2's environment change."""

    name: str
    base: Path
    clusters: Path
    shift: Path
    what: str
    offline_views: bool = False
    """Fig. 2's twin trains on its live view (the backhaul plus its learned pattern's forecast)
    and a PPO trained on its onboard view (``shift_ppo``) is drawn beside the paper's PPO (which
    sees the truth in every set); False: every learner on the truth."""
    shift_ppo: str = "delayed"
    """The perception (:func:`methods.perception_of`) of Fig. 2's PPO trained on its onboard view."""
    change_t_s: float = 600.0
    """Fig. 6: the time the changed clusters' requests move (0: their pattern moves)."""
    regime_age: str = "delay"
    """The regime map's axis of the onboard view's age: the `sensing` link's ``delay``, or its
    ``contact_period`` (a set whose DBS hears the sensors in contact windows)."""


SCENARIO_SETS = {
    "paper": ScenarioSet("paper", PAPER, CLUSTERS10, SHIFT,
                         "scenarios/paper.toml: Table I, per-flight request peaks, sensing 900 s late"),
    "paper_dt": ScenarioSet("paper_dt", ROOT / "scenarios" / "paper_dt.toml", ROOT / "scenarios" / "clusters10_dt.toml",
                            ROOT / "scenarios" / "shift_pattern_dt.toml",
                            "scenarios/paper_dt.toml: recurring request patterns, short leads and lifetimes, "
                            "sensing in contact windows", offline_views=True, shift_ppo="delayed", change_t_s=0.0,
                            regime_age="contact_period"),
    "paper_late": ScenarioSet("paper_late", ROOT / "scenarios" / "paper_late.toml",
                              ROOT / "scenarios" / "clusters10_late.toml", ROOT / "scenarios" / "shift_late.toml",
                              "scenarios/paper_late.toml: short-lived requests the ground network hears of 15 min "
                              "ahead, the DBS's own view 30 min late", offline_views=True),
}


def scenario_of(nums: dict) -> Path:
    """The base scenario a figure's ``numbers.json`` was flown on (``"scenario"``, relative to
    the repository; runs that kept none flew scenarios/paper.toml)."""
    return ROOT / nums.get("scenario", "scenarios/paper.toml")


def scenario_key(path: Path) -> str:
    """``path`` as :func:`scenario_of` reads it back."""
    p = Path(path).resolve()
    return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else str(p)


@dataclass(frozen=True)
class Size:
    name: str
    seeds: tuple = (0, 1, 2)
    """Training seeds (PPO and the twin's GAIL): confidence intervals are across them."""
    ppo: TrainSpec = field(default_factory=TrainSpec)
    """PPO training (offline, with the intent)."""
    twin_epochs: int = 60
    """GAIL epochs the twin trains once the historical demonstrations have arrived over `air`."""
    twin_steps: int = 4000
    twin_worlds: int = 4096
    historical: int = 500
    """Expert flights the DBS publishes over `air` before flying (the twin's demonstrations)."""
    eval_every: int = 5
    eval_seeds: int = 200
    cdf_flights: int = 500
    """Fig. 3: live flights per method in total (split across the seeds, distinct worlds)."""
    flights: int = 40
    """Live flights per point of the sweeps (figs. 5, 6 and the link sweeps)."""
    shift_pre: int = 100
    shift_post: int = 60
    shift_demos: int = 200
    clusters: tuple = (2, 3, 4, 5, 6, 7, 8, 9, 10)
    cluster_flights: int = 40
    """Fig. 5: live flights per cluster count, seed and method."""
    live_seeds: tuple = (0, 1, 2)
    """Training seeds whose models fly the live sweeps (Fig. 6 and the link sweeps)."""
    sweep_seeds: tuple = (0, 1, 2)
    sweep_epochs: int = 60
    sweep_demos: int = 300
    sweep_eval_every: int = 1
    """Figs. 5 and 7: the short per-cluster-count runs are evaluated every this many epochs (1:
    Fig. 7's epochs to converge are then not multiples of a coarse evaluation step)."""
    portions: tuple = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
    delays: tuple = (0.0, 300.0, 600.0, 900.0, 1800.0)
    noises: tuple = (0.0, 0.5, 1.0, 2.0, 3.0)
    air_losses: tuple = (0.0, 0.2, 0.5, 0.8, 1.0)
    regime_leads: tuple = (60.0, 120.0, 300.0, 900.0)
    """The regime map's announcement leads (s)."""
    regime_periods: tuple = (0.0, 300.0, 900.0, 1800.0)
    """... its sensing contact periods (s; 0: always connected), for a set whose onboard view's
    age is a contact period (``ScenarioSet.regime_age``)."""
    regime_delays: tuple = (0.0, 600.0, 1800.0, 3600.0)
    """... its sensing delays (s), for the other sets."""
    regime_window: float = 60.0
    """... the contact window in each period (s)."""
    regime_noises: tuple = (0.0, 0.5, 1.0, 2.0)
    """... its sensing noise levels (multiples of the scenario's [perception] sigmas)."""
    regime_flights: int = 40
    regime_seeds: tuple = (0, 1)
    cause_flights: int = 10
    """The fleet's cause table: the first this many of each seed's live worlds, flown again offline
    by the twin's planner one cause at a time (experiments/fig_fleet.py, CAUSES)."""


SIZES = {
    "quick": Size("quick", seeds=(0,), ppo=TrainSpec(epochs=3, steps_per_epoch=300, train_worlds=64, eval_every=1,
                                                       eval_seeds=20),
                  twin_epochs=3, twin_steps=300, twin_worlds=64, historical=16, eval_every=1, eval_seeds=20,
                  cdf_flights=3, flights=1, shift_pre=2, shift_post=2, shift_demos=16, clusters=(2, 3),
                  cluster_flights=1, live_seeds=(0,), sweep_seeds=(0,), sweep_epochs=2, sweep_demos=16,
                  portions=(0.0, 1.0), delays=(900.0,), noises=(2.0,), air_losses=(1.0,),
                  regime_leads=(120.0,), regime_periods=(1800.0,), regime_delays=(1800.0,), regime_noises=(2.0,),
                  regime_flights=1, regime_seeds=(0,), cause_flights=1),
    "medium": Size("medium", seeds=(0, 1, 2), ppo=TrainSpec(epochs=30, steps_per_epoch=4000, train_worlds=2048,
                                                                eval_every=5, eval_seeds=200),
                   twin_epochs=30, twin_steps=4000, twin_worlds=2048, historical=300, eval_every=5,
                   eval_seeds=200, cdf_flights=500, flights=30, shift_pre=25, shift_post=20, shift_demos=150,
                   clusters=(2, 4, 6, 8, 10), live_seeds=(0, 1, 2), sweep_seeds=(0, 1, 2), sweep_epochs=25,
                   cluster_flights=10, sweep_demos=150, portions=(0.0, 0.2, 0.6, 1.0), delays=(0.0, 900.0, 1800.0),
                   noises=(0.0, 1.0, 3.0), air_losses=(0.0, 1.0), regime_leads=(60.0, 300.0, 900.0),
                   regime_periods=(0.0, 900.0, 1800.0), regime_delays=(0.0, 900.0, 1800.0),
                   regime_noises=(0.0, 1.0, 2.0), regime_flights=30,
                   regime_seeds=(0,)),
    "full": Size("full", ppo=TrainSpec(epochs=150, eval_every=5, eval_seeds=200), twin_epochs=150),
}


def allow_scenarios_under(directory: Path) -> None:
    """Put ``directory`` on the scenario search path (``$DRONETWIN_SCENARIO_PATH``, read by
    bridge.tomlfile and inherited by the processes a run starts), so the scenario files a run
    writes in it may extend one another across its subdirectories."""
    from bridge.tomlfile import SEARCH_PATH_ENV

    d = str(Path(directory).resolve())
    parts = [p for p in os.environ.get(SEARCH_PATH_ENV, "").split(os.pathsep) if p]
    if d not in parts:
        os.environ[SEARCH_PATH_ENV] = os.pathsep.join([d, *parts])


class Context:
    """One run: ``results/<run>/``, the size, and a cache of trained models."""

    def __init__(self, size: Size, out: Path, reuse: Path | None = None, scenarios: ScenarioSet | None = None,
                 executor=None, methods: tuple | None = None):
        """``methods``: fly only these (``--methods``; brute force always); None: every one."""
        self.methods = None if methods is None else tuple(dict.fromkeys(("brute_force", *methods)))

        self.executor = executor or Executor()
        self.size, self.out = size, Path(out)
        self.scenarios = scenarios or SCENARIO_SETS["paper"]
        self.base = self.scenarios.base
        self.out.mkdir(parents=True, exist_ok=True)
        allow_scenarios_under(self.out)  # the run's own scenario files extend one another
        self.models = self.out / "models"
        self.reuse = reuse
        self.t0 = time.monotonic()
        self.numbers: dict[str, dict] = {}

    def chosen(self, methods) -> tuple:
        """Those of ``methods`` this run flies (``--methods``), in their order."""
        return tuple(m for m in methods if self.methods is None or m in self.methods)

    # -------------------------------------------------------------- units
    def map(self, fn, items, desc: str) -> list:
        """``[fn(self, item) for item in items]``, each item one unit of work run by the
        invocation's executor (experiments.executor: here, in worker processes or on a Ray
        cluster); ``fn`` is a module-level function whose output is kept in the run directory."""
        return self.executor.map(self, fn, items, desc)

    def trained(self, specs: list[dict], desc: str) -> list[dict]:
        """The models of ``specs`` (each ``{"kind": "ppo" | "twin", **keyword arguments of that
        method}``), each trained once (one unit per distinct spec) or read back, in order."""
        keys = [json.dumps(s, default=repr, sort_keys=True) for s in specs]
        by = dict(zip(keys, specs))
        got = dict(zip(by, self.map(model_unit, list(by.values()), desc)))
        return [got[k] for k in keys]

    @contextmanager
    def locked(self, d: Path):
        """One maker at a time of the kept output ``d`` (an exclusive lock on ``d.lock`` beside
        it): units running at the same time that need the same model train it once, the
        others wait and read it back."""
        import fcntl

        d = Path(d)
        d.parent.mkdir(parents=True, exist_ok=True)
        with open(d.with_name(d.name + ".lock"), "w") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            yield

    # -------------------------------------------------------------- models
    def ppo(self, seed: int, scenario: Path | None = None, tag: str = "paper", spec: TrainSpec | None = None,
            perception: str = "truth", dbs: int = 0) -> dict:
        """A PPO policy trained on ``perception`` (:func:`methods.perception_of`: the truth for
        the paper's PPO, a method's own view for ours, :attr:`methods.Method.policy`), once per
        run and cached: ``{"policy", "curve", ...}``.
        ``dbs``: for DBS ``dbs`` of the scenario's fleet (alone: its origin, battery, intent)."""
        scenario = scenario or self.base
        spec = spec or self.size.ppo
        d = self.models / (f"ppo_{tag}_{perception}_s{seed}" + (f"_dbs{dbs}" if dbs else ""))
        request = _request(scenario, seed=seed, perception=perception, **asdict(spec), **({"dbs": dbs} if dbs else {}))
        with self.locked(d):
            kept = self._kept(d, request)
            if kept is not None:
                return kept
            shutil.rmtree(d, ignore_errors=True)  # another request's model (or a torn one): train afresh
            r = train("ppo", scenario, d, seed, spec, progress=f"[{tag} {perception}{f' DBS {dbs}' if dbs else ''}] ",
                      perception=perception, dbs=dbs)
            r["request"] = request
            write_json(d / "meta.json", r)
            return r

    def twin(self, seed: int, scenario: Path | None = None, tag: str = "paper", epochs: int | None = None,
             historical: int | None = None, eval_every: int | None = None) -> dict:
        """The twin trained *live*: the DBS publishes ``historical`` expert flights over `air`,
        the twin stores them and trains ``twin_epochs`` GAIL epochs inside the lockstep
        barrier, then actuates one flight.  The experiment evaluates the twin's policy on the
        held-out worlds every ``eval_every`` epochs (scoring needs the intent, which only the
        experiment holds; the twin never sees the scores).  Cached: ``{"ckpt_dir", "curve"}``."""
        scenario = scenario or self.base
        d = self.models / f"twin_{tag}_s{seed}"
        sz = self.size
        n_ep = sz.twin_epochs if epochs is None else epochs
        n_hist = sz.historical if historical is None else historical
        every = sz.eval_every if eval_every is None else eval_every
        request = _request(scenario, seed=seed, epochs=n_ep, historical=n_hist, eval_every=every,
                           eval_seeds=sz.eval_seeds, steps_per_epoch=sz.twin_steps, train_worlds=sz.twin_worlds)
        with self.locked(d):
            return self._twin(d, request, scenario, seed, tag, n_ep, n_hist, every)

    def _twin(self, d: Path, request: dict, scenario: Path, seed: int, tag: str, n_ep: int, n_hist: int,
              every: int) -> dict:
        from learning.evaluate import eval_pool, evaluate_act
        from physical.scenario import load

        sz = self.size
        kept = self._kept(d, request)
        if kept is not None:
            return kept
        sc_phys = load(scenario, role="physical")
        curve = []

        def held_out(tw):
            """The twin's policy on the held-out worlds, seen as the twin sees (the backhaul,
            and its forecast with the pattern it has learned so far)."""
            from physical.perception import Perception
            from physical.endpoint import link_spec

            seen = Perception.through(sc_phys, link_spec(sc_phys, "backhaul", "up"), forecast=tw.mirror.pattern)
            return float(evaluate_act(tw.trainer.policy_act, eval_pool(sc_phys, sz.eval_seeds, seen)).mean())

        def instrument(tw):
            orig = tw.trainer.train_epoch
            if not curve:
                curve.append((0, held_out(tw)))

            def train_epoch():
                m = orig()
                e = tw.trainer.epoch
                if e % every == 0 or e == n_ep:
                    curve.append((e, held_out(tw)))
                    log(f"[{tag}] twin seed {seed}: epoch {e}/{n_ep} ({len(tw.trainer.demos)} demos "
                        f"over the link) held-out utility {curve[-1][1]:.4f}")
                return m

            tw.trainer.train_epoch = train_epoch

        opts = TwinOptions(steps_per_epoch=sz.twin_steps, train_worlds=sz.twin_worlds, warmup_epochs=n_ep,
                           max_epochs=n_ep, min_demos=max(1, int(0.9 * n_hist)), seed=seed)
        t0 = time.monotonic()
        shutil.rmtree(d / "live", ignore_errors=True)  # an interrupted run's twin state: start afresh
        r = run_live(scenario, d / "live", flights=1, onboard=None, twin=opts, historical=n_hist,
                     on_twin=instrument, checkpoint=True)
        if r.twin_epochs < 1:
            raise RuntimeError(f"the twin trained no epoch (demonstrations received: {r.twin_demos})")
        sent = n_hist + (len(r.summaries) if load(scenario).live.hindsight_demos else 0)  # + each flight's own
        res = {"ckpt_dir": str(d / "live" / "twin" / "ckpt"), "curve": curve, "epochs": r.twin_epochs,
               "demos_received": r.twin_demos, "demos_sent": sent, "historical": n_hist, "wall_s": time.monotonic() - t0,
               "request": request}
        write_json(d / "meta.json", res)
        return res

    def _kept(self, d: Path, request: dict) -> dict | None:
        """The model in ``d`` if it was made for the same request (training settings, seed,
        scenario text), else one of the same name and request from ``--reuse RUN``, else None."""
        if _meta_request(d) == request:
            return json.loads((d / "meta.json").read_text())
        if self._reused(d, request):
            return json.loads((d / "meta.json").read_text())
        return None

    def _reused(self, d: Path, request: dict) -> bool:
        """Copy a model of the same name and request from another run directory (``--reuse RUN``)."""
        src = None if self.reuse is None else self.reuse / "models" / d.name
        if src is None or _meta_request(src) != request:
            return False
        shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(src, d)
        meta = json.loads((d / "meta.json").read_text())
        for k in ("policy", "ckpt_dir", "state"):  # paths inside the copied directory
            if k in meta:
                meta[k] = str(d / Path(meta[k]).resolve().relative_to(src.resolve()))
        (d / "meta.json").write_text(json.dumps(meta))
        log(f"reused {src}")
        return True

    def twin_eval_options(self, twin: dict, seed: int) -> TwinOptions:
        """A twin that restores a trained checkpoint and does not train further."""
        return TwinOptions(steps_per_epoch=200, train_worlds=16, warmup_epochs=0, max_epochs=int(twin["epochs"]),
                           min_demos=1, seed=seed, restore_from=Path(twin["ckpt_dir"]))

    # -------------------------------------------------------------- output
    def fig_dir(self, name: str) -> Path:
        d = self.out / name
        d.mkdir(parents=True, exist_ok=True)
        return d

    def record(self, name: str, numbers: dict, section: str) -> None:
        d = self.fig_dir(name)
        (d / "numbers.json").write_text(json.dumps(numbers, indent=2, default=float))
        (d / "section.md").write_text(section)
        self.numbers[name] = numbers


def _request(scenario: Path, **settings) -> dict:
    """What a cached model was made from (compared after a JSON round trip)."""
    return json.loads(json.dumps({"scenario": Path(scenario).read_text(), **settings}))


def _meta_request(d: Path) -> dict | None:
    try:
        return json.loads((d / "meta.json").read_text()).get("request")
    except (OSError, ValueError):
        return None


def write_csv(path: Path, header: list[str], rows) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for r in rows:
            w.writerow([f"{x:.6g}" if isinstance(x, (float, np.floating)) else x for x in r])


def write_flights_csv(path: Path, keys: list[str], results: dict) -> None:
    """Every live flight of a sweep, one row each: ``results`` maps a tuple of ``keys`` values
    (e.g. (clusters, seed)) to ``evaluate_methods``' output (a method that was not flown: None)."""
    write_csv(path, [*keys, "method", "world_seed", "utility"],
              [(*k, m, int(ws), float(u)) for k, res in results.items() for m, r in res.items() if r
               for ws, u in zip(r["world_seeds"], r["utilities"])])


def read_csv(path: Path) -> list[dict]:
    """The rows of a CSV this package wrote (strings: the caller converts)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def kept_flights(path: Path, keys: list[str]) -> tuple[int, int] | None:
    """(training seeds, live flights per point, seed and method) of a sweep's ``flights.csv``
    (``keys``: its columns before ``method``, the seed's among them); None where the run kept
    none (older runs)."""
    if not Path(path).is_file():
        return None
    count: dict[tuple, int] = {}
    for r in read_csv(path):
        k = (*(r[c] for c in keys), r["method"])
        count[k] = count.get(k, 0) + 1
    return len({r["seed"] for r in read_csv(path)}), min(count.values())


# ---------------------------------------------------------------------------- figures
# Every figure is drawn by its module's ``draw`` function from the CSVs and numbers.json in
# its directory (``python -m experiments.report --redraw DIR`` draws them again from there).
@dataclass(frozen=True)
class Style:
    """How one method looks in every figure."""

    color: str
    marker: str
    ls: object
    label: str

    def kw(self) -> dict:
        return {"color": self.color, "marker": self.marker, "ls": self.ls}


STYLE: dict[str, Style] = {
    "brute_force": Style("#000000", "s", ":", LABELS["brute_force"]),
    "ppo": Style("#0072B2", "o", "-", LABELS["ppo"]),
    "ppo_erroneous": Style("#D55E00", "v", "-.", LABELS["ppo_erroneous"]),
    "ppo_delayed": Style("#E69F00", "^", "--", LABELS["ppo_delayed"]),
    "proposed": Style("#009E73", "D", "-", LABELS["proposed"]),
    # beyond the paper: a PPO on a perfect current link, the baselines retrained on their own view
    # (each in its paper counterpart's colour, dotted), the twin planning on its inferred intent
    "ppo_current": Style("#56B4E9", "o", (0, (1, 1)), LABELS["ppo_current"]),
    "ppo_erroneous_own": Style("#D55E00", "<", ":", LABELS["ppo_erroneous_own"]),
    "ppo_delayed_own": Style("#E69F00", ">", ":", LABELS["ppo_delayed_own"]),
    "proposed_window": Style("#CC79A7", "P", (0, (6, 2, 1, 2)), "proposed, recent demos only"),
    "proposed_detect": Style("#56B4E9", "X", (0, (2, 1.5)), "proposed, finds the change itself"),
    # a fleet (experiments.fig_fleet): its joint plan is brute force's, its twin the proposed method's
    "independent_plans": Style("#000000", "o", "--", "independent exact plans"),
    "proposed_alone": Style("#009E73", "d", ":", "twin, not coordinated"),
    "proposed_planned": Style("#CC79A7", "*", "-", LABELS["proposed_planned"]),
}
"""The one style table: a colour (the Okabe-Ito palette, which colour-blind readers can tell
apart), a marker, a line style and a legend label per method, the same in every figure."""
REFERENCE = "#7f7f7f"
"""Reference lines that are no method (a threshold, the moment of a change)."""
BACKGROUND = "#ffffff"
"""The figures' background: a hatched bar's face, the edge between solid bars."""


def plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as p

    return p


def dodge(xs, n: int, frac: float = 0.5) -> list[float]:
    """Horizontal offsets for ``n`` series drawn at the same ``xs``, spread over ``frac`` of the
    smallest spacing of the xs (or of a sixth of their range, if that is less: two far-apart xs
    do not get offsets that read as other xs), so that each series' intervals stay visible."""
    u = np.unique(np.asarray(list(xs), float))
    step = min(float(np.min(np.diff(u))), float(u[-1] - u[0]) / 6) if len(u) > 1 else 1.0
    if n < 2:
        return [0.0] * n
    return [float(x) for x in np.linspace(-frac * step / 2, frac * step / 2, n)]


def errorbar_ci(ax, xs, cis, method: str, dx: float = 0.0, label: str | None = None, **kw):
    """Plot ``(mean, lo, hi)`` intervals at ``xs`` (shifted by ``dx``) as points with error bars
    in ``method``'s style (no bar where there is no interval: NaN bounds, ``stats.mean_ci`` of
    one value)."""
    m, lo, hi = np.array([tuple(c) for c in cis], float).reshape(-1, 3).T
    yerr = np.nan_to_num([m - lo, hi - m], nan=0.0)
    s = STYLE[method]
    return ax.errorbar(np.asarray(list(xs), float) + dx, m, yerr=yerr, capsize=2.5, lw=1.3, ms=5, elinewidth=1.1,
                       label=s.label if label is None else label, **s.kw(), **kw)


def ci_note(seeds: int, flights: int | None, what: str = "live flights") -> str:
    """What a :func:`stats.seed_ci` interval is, for a figure's note."""
    each = f" of its {flights} {what}" if flights else ""
    if seeds >= 3:
        return f"95% t-intervals across the {seeds} training seeds (each seed's mean{each})"
    pooled = f"the {seeds * flights} pooled {what}" if flights else f"the pooled {what}"
    return (f"95% t-intervals over {pooled} ({seeds} training seed{'s' if seeds != 1 else ''}: too few to take "
            "them across seeds)")


def legend_below(fig, axes, note: str | None = None, ncol: int | None = None) -> None:
    """One legend for the figure, below its axes (outside the data), with ``note`` (what the
    bars or bands are) as its heading; labels shared by several axes appear once."""
    import textwrap

    seen: dict[str, object] = {}
    for ax in np.atleast_1d(axes):
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    order = [s.label for s in STYLE.values()]  # the methods in the table's order, then anything else
    rank = {lab: max(((len(o), i) for i, o in enumerate(order) if lab.startswith(o)), default=(0, len(order)))[1]
            for lab in seen}  # the longest label it starts with ("PPO erroneous perception", not "PPO")
    seen = dict(sorted(seen.items(), key=lambda kv: rank[kv[0]]))
    width = int(fig.get_figwidth() * 15)
    title = "\n".join(textwrap.wrap(note, width)) if note else None
    fig.legend(list(seen.values()), list(seen), loc="outside lower center", ncol=ncol or max(1, min(len(seen), 3)),
               fontsize=8, frameon=False, title=title, title_fontsize=7.5)


def save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=120)
    plt().close(fig)
    return path


def require(cond: bool, msg: str) -> None:
    if not cond:
        raise UsageError(msg)


def evaluate_methods(ctx: Context, tag: str, seed: int, flights: int, scenario: Path | None = None,
                     methods=None, world_block: int | None = None, extra_tables: dict | None = None,
                     events: list | None = None, delay: float | None = None, noise: float | None = None,
                     ppo_tag: str | None = None, twin_tag: str | None = None, twin_info: dict | None = None,
                     ppo_info: dict | None = None) -> dict:
    """Every method (default: all, :data:`methods.METHODS`) on the same ``flights`` live worlds
    with the models of training seed ``seed``; each onboard method flies the PPO its
    :class:`methods.Method` names (trained on the truth for the paper's, on its own view for
    ours; ``ppo_info``: {training perception: model} given instead).  ``world_block`` shifts the
    world seeds (distinct realisations per block).  Models trained here are named by
    ``ppo_tag`` / ``twin_tag`` (default: "paper" on the run's base scenario, else the scenario
    file's name).  Returns ``{method: result dict}`` (see :func:`harness.run_method`)."""
    methods = methods or ALL_METHODS
    scenario, _, _ = _own_tags(ctx, scenario, ppo_tag, twin_tag)
    specs = model_specs(ctx, seed, scenario, methods, ppo_tag, twin_tag, ppo_info, twin_info)
    tables = dict(extra_tables or {})
    if world_block is not None:
        tables["live"] = {**tables.get("live", {}), "world_seed_offset": 3_000_000 + 100_000 * world_block}
    views = {METHODS[m].policy for m in methods} - {None}
    ppo = {v: (ppo_info or {}).get(v) or model_unit(ctx, specs[f"ppo_{v}"]) for v in views}
    tw = None
    if any(METHODS[m].twin for m in methods):
        tw = twin_info or model_unit(ctx, specs["twin"])
    out = {}
    for m in methods:
        d = ctx.out / "live" / tag / f"s{seed}" / m
        pol = METHODS[m].policy
        r = run_method(m, scenario, d, flights, ppo_policy=ppo[pol]["policy"] if pol else None,
                       twin=ctx.twin_eval_options(tw, seed) if METHODS[m].twin else None,
                       delay=delay, noise=noise, extra_tables=tables, events=events)
        out[m] = r
        if flights >= 20:
            log(f"[{tag}] seed {seed}: {m} {flights} flights, mean {np.mean(r['utilities']):.3f} ({r['wall_s']:.0f} s)")
    if len(methods) > 1:
        log(f"[{tag}] seed {seed}: " + ", ".join(f"{m} {np.mean(r['utilities']):.3f}" for m, r in out.items()))
    return out


def _own_tags(ctx: Context, scenario, ppo_tag, twin_tag) -> tuple[Path, str, str]:
    """The scenario (default the run's base) and the names of the models trained on it (default:
    "paper" on the run's base scenario, else the scenario file's name)."""
    scenario = scenario or ctx.base
    own = "paper" if Path(scenario).resolve() == Path(ctx.base).resolve() else Path(scenario).stem
    return scenario, ppo_tag or own, twin_tag or own


def model_specs(ctx: Context, seed: int, scenario: Path | None = None, methods=None, ppo_tag: str | None = None,
                twin_tag: str | None = None, ppo_info: dict | None = None, twin_info: dict | None = None,
                **_flown) -> dict:
    """The models :func:`evaluate_methods` flies for those arguments and is not given
    (``ppo_info`` / ``twin_info``): ``{"ppo_<training perception>": PPO spec, "twin": twin spec}``
    (:meth:`Context.trained`)."""
    methods = methods or ALL_METHODS
    scenario, ppo_tag, twin_tag = _own_tags(ctx, scenario, ppo_tag, twin_tag)
    views = sorted({METHODS[m].policy for m in methods} - {None} - set(ppo_info or {}))
    out = {f"ppo_{v}": {"kind": "ppo", "seed": seed, "scenario": scenario, "tag": ppo_tag, "perception": v}
           for v in views}
    if any(METHODS[m].twin for m in methods) and twin_info is None:
        out["twin"] = {"kind": "twin", "seed": seed, "scenario": scenario, "tag": twin_tag}
    return out


def model_unit(ctx: Context, spec: dict) -> dict:
    """A unit: the model of ``spec`` (``{"kind": "ppo" | "twin", **keyword arguments}``),
    trained, or read back where it is kept."""
    kw = dict(spec)
    return getattr(ctx, kw.pop("kind"))(**kw)


def method_unit(ctx: Context, call: dict) -> dict:
    """A unit: :func:`evaluate_methods` of ``call`` (its keyword arguments; one method)."""
    return evaluate_methods(ctx, **call)


def evaluate_many(ctx: Context, calls: list[dict], desc: str) -> list[dict]:
    """:func:`evaluate_methods` for each of ``calls`` (its keyword arguments), fanned out by the
    run's executor: first every model they need (one unit each), then one unit per call and
    method.  Returns one ``{method: result}`` per call, in order."""
    calls = [{**c, "methods": ctx.chosen(c.get("methods") or ALL_METHODS)} for c in calls]
    ctx.trained([s for c in calls for s in model_specs(ctx, **c).values()], f"{desc}: models")
    units = [(i, m) for i, c in enumerate(calls) for m in c["methods"]]
    got = ctx.map(method_unit, [{**calls[i], "methods": (m,)} for i, m in units], desc)
    out: list[dict] = [{} for _ in calls]
    for (i, m), r in zip(units, got):
        out[i][m] = r[m]
    for c, o in zip(calls, out):
        log(f"[{c['tag']}] seed {c['seed']}: " + ", ".join(f"{m} {np.mean(r['utilities']):.3f}" for m, r in o.items()))
    return out
