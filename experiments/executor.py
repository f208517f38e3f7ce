"""Where an experiment's units run: ``--executor serial | local [--jobs N] | ray[:ADDRESS]``.

A *unit* is one call ``fn(ctx, item)`` of a module-level function: a training run of one seed
and variant, one method's live flights at one point of a sweep, one curve across a change.
Its output is kept in the run directory (``meta.json`` of a model, ``result.json`` of a live
run), and a unit whose output is kept returns it without working again: that is how an
interrupted sweep resumes, and why where a unit ran does not matter to the result.  A figure
hands its units to :meth:`experiments.common.Context.map` stage by stage (the models first,
then the live runs that fly them) and assembles the results in its own order.

=========================  ==========================================================================
``serial``                 every unit in this process, one after the other
``local``                  a pool of ``--jobs`` worker processes on this machine (default: one per
                           core; started once, by ``spawn``, and kept for the whole invocation)
``ray``                    a Ray cluster (the optional extra ``.[cluster]``): ``ray`` starts one on
                           this machine, ``ray:auto`` joins the one running here, ``ray:HOST:PORT``
                           or ``ray:ray://HOST:10001`` a remote one; one CPU per unit
=========================  ==========================================================================

Every unit gets its own run directory under ``--out`` and, for a live run, its own free zenoh
port.  A unit that raises, or whose worker dies, is retried once (a dead worker breaks the local
pool, and every unit in flight then uses up its retry: the pool cannot tell which one died); one
that fails twice is reported (its item, its error) and the invocation ends with exit code 1 after the other units
are done, so their outputs are kept for the next run.  With ``local`` and ``ray`` the run
directory must be on a filesystem every worker sees (on one machine it is; on a cluster, a
shared one): each unit checks, and says so if it is not.
"""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from .output import NO_BARS_ENV, WORK, UsageError, log, progress_bar
PASSED_ENV = ("DRONETWIN_KEY", "DRONETWIN_SCENARIO_PATH", "OMP_NUM_THREADS")
"""What a worker needs of the invoking process's environment (the run's HMAC key, the scenario
search path, one thread per unit)."""


class UnitsFailed(Exception):
    """Units that failed twice (after their retry); the others are done and kept."""


class NotShared(Exception):
    """A worker does not see the run directory: not retried (it would fail again)."""


@dataclass(frozen=True)
class ContextSpec:
    """What a worker rebuilds the invoking process's :class:`experiments.common.Context` from."""

    size: Any
    out: Path
    reuse: Path | None
    scenarios: Any
    token: str
    """The name of a file the invoking process wrote in ``out/.executor``: a worker that cannot
    see it is not on the run directory's filesystem."""
    kind: Any = None
    """The context's class (pickled by reference: the worker imports it)."""


_CONTEXTS: dict = {}


def run_unit(spec: ContextSpec, fn: Callable, item, env: dict) -> tuple[Any, int]:
    """One unit in a worker: ``(fn(ctx, item), pieces of work done)``."""
    os.environ.update(env)
    os.environ[NO_BARS_ENV] = "1"
    if not (Path(spec.out) / ".executor" / spec.token).is_file():
        import socket

        raise NotShared(f"run directory {spec.out} is not visible on {socket.gethostname()}: on a cluster, --out "
                        "must be on a filesystem every node mounts at the same path")
    ctx = _CONTEXTS.get(spec.token)
    if ctx is None:
        ctx = _CONTEXTS[spec.token] = spec.kind(spec.size, spec.out, spec.reuse, spec.scenarios)
    work0 = WORK["done"]
    return fn(ctx, item), WORK["done"] - work0


def _worker_init() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the invoking process stops the sweep (and the workers)


def describe(fn: Callable, item) -> str:
    text = repr(item)
    return f"{fn.__module__.rsplit('.', 1)[-1]}.{fn.__name__}({text if len(text) <= 160 else text[:157] + '...'})"


class Sweep:
    """The one progress bar of an invocation: units done / known so far, running, retried,
    failed, and time left at the rate so far (its total grows as the figures hand over their
    stages)."""

    def __init__(self):
        self.total = self.done = self.running = self.retried = self.failed = 0
        self.bar = None

    def add(self, n: int, desc: str) -> None:
        self.total += n
        if self.bar is None:
            self.bar = progress_bar(total=self.total, desc="units", unit="unit")
        self.bar.total = self.total
        self.bar.set_description(f"units ({desc})", refresh=False)
        self.show()

    def show(self) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(f"running {self.running}, retried {self.retried}, failed {self.failed}")

    def finished(self) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.update()
        self.show()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class Executor:
    """Runs the units of :meth:`map`; subclasses say where."""

    name = "serial"
    jobs = 1

    def __init__(self):
        self.sweep = Sweep()

    def map(self, ctx, fn: Callable, items: list, desc: str) -> list:
        """``[fn(ctx, item) for item in items]``, each item a unit: retried once, reported if it
        fails twice (:class:`UnitsFailed`, after every other unit is done)."""
        items = list(items)
        if not items:
            return []
        self.sweep.add(len(items), desc)
        results: list = [None] * len(items)
        tries = [0] * len(items)
        failed: dict[int, str] = {}
        pending = list(range(len(items)))
        spec = self._spec(ctx)

        def ended(i: int, value=None, error: BaseException | None = None, work: int = 0) -> None:
            if error is None:
                results[i] = value
                WORK["done"] += work
                self.sweep.finished()
                return
            if isinstance(error, (UsageError, NotShared)):
                raise error
            tries[i] += 1
            what = f"{describe(fn, items[i])}: {type(error).__name__}: {(str(error).strip().splitlines() or [''])[-1]}"
            if tries[i] < 2:
                self.sweep.retried += 1
                log(f"unit {what}; retrying it once")
                pending.append(i)
            else:
                self.sweep.failed += 1
                failed[i] = what
                log(f"unit failed twice, left out: {what}")
                self.sweep.finished()

        self._run(ctx, spec, fn, items, pending, ended)
        if failed:
            raise UnitsFailed(f"{len(failed)} of {len(items)} units of {desc} failed twice (each is named above; "
                              "the others are kept)")
        return results

    def _spec(self, ctx) -> ContextSpec | None:
        return None

    def _run(self, ctx, spec, fn, items, pending: list, ended) -> None:
        while pending:
            i = pending.pop(0)
            self.sweep.running = 1
            try:
                value = fn(ctx, items[i])
            except Exception as e:  # noqa: BLE001 - retried once, then reported
                self.sweep.running = 0
                ended(i, error=e)
            else:
                self.sweep.running = 0
                ended(i, value)

    def close(self) -> None:
        self.sweep.close()


class _Pooled(Executor):
    """An executor whose units run in other processes: they rebuild the context from a spec."""

    def _spec(self, ctx) -> ContextSpec:
        d = Path(ctx.out) / ".executor"
        d.mkdir(parents=True, exist_ok=True)
        if not getattr(self, "_token", None):
            self._token, self._dir = secrets.token_hex(8), d
            (d / self._token).write_text(f"{os.getpid()}\n")
        return ContextSpec(ctx.size, Path(ctx.out).resolve(), None if ctx.reuse is None else Path(ctx.reuse).resolve(),
                           ctx.scenarios, self._token, type(ctx))

    @staticmethod
    def env() -> dict:
        return {k: os.environ[k] for k in PASSED_ENV if k in os.environ}

    def close(self) -> None:
        super().close()
        if getattr(self, "_token", None):
            (self._dir / self._token).unlink(missing_ok=True)


class Local(_Pooled):
    """A pool of worker processes on this machine (``spawn``ed once, kept across the figures)."""

    name = "local"

    def __init__(self, jobs: int):
        super().__init__()
        self.jobs = jobs
        self.pool = None

    def _pool(self):
        if self.pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self.pool = ProcessPoolExecutor(self.jobs, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_worker_init)
        return self.pool

    def _run(self, ctx, spec, fn, items, pending: list, ended) -> None:
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        running: dict = {}
        env = self.env()
        while pending or running:
            while pending and len(running) < self.jobs:  # at most one unit per worker in flight: a
                i = pending.pop(0)  # worker's death costs a try only to the units it was running
                running[self._pool().submit(run_unit, spec, fn, items[i], env)] = i
            self.sweep.running = len(running)
            self.sweep.show()
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            broken = False
            for f in done:
                i = running.pop(f)
                try:
                    value, work = f.result()
                except BrokenProcessPool as e:
                    broken = True
                    ended(i, error=RuntimeError(f"its worker process died ({e})"))
                except Exception as e:  # noqa: BLE001
                    ended(i, error=e)
                else:
                    ended(i, value, work=work)
            if broken:  # every unit in flight went down with the pool: a new pool for the rest
                for f, i in list(running.items()):
                    running.pop(f)
                    ended(i, error=RuntimeError("its worker pool broke"))
                self.pool.shutdown(wait=False, cancel_futures=True)
                self.pool = None
        self.sweep.running = 0

    def close(self) -> None:
        super().close()
        if self.pool is not None:
            procs = list(getattr(self.pool, "_processes", {}).values())
            self.pool.shutdown(wait=False, cancel_futures=True)  # idle workers leave at once
            for p in procs:
                p.join(3)
            for p in procs:  # a stopped sweep: units in flight are lost (their outputs are kept only when done)
                if p.is_alive():
                    p.terminate()
                    p.join(10)
            self.pool = None


class Ray(_Pooled):
    """Units as Ray tasks of one CPU each."""

    name = "ray"

    def __init__(self, address: str | None):
        super().__init__()
        self.address = address
        self.remote = None

    def _start(self):
        if self.remote is None:
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            try:
                import ray
            except ImportError:
                raise UsageError("--executor ray: Ray is not installed (pip install -e '.[cluster]')") from None
            kw: dict = {"log_to_driver": True, "logging_level": "WARNING"}  # the environment goes with each task
            if self.address is None:
                kw.update(include_dashboard=False, _node_ip_address="127.0.0.1")
            ray.init(address=self.address, **kw)
            self.jobs = max(1, int(ray.cluster_resources().get("CPU", 1)))
            self.remote = ray.remote(num_cpus=1, max_retries=0)(run_unit)
        return self.remote

    def _run(self, ctx, spec, fn, items, pending: list, ended) -> None:
        import ray

        remote = self._start()
        running: dict = {}
        while pending or running:
            while pending:
                i = pending.pop(0)
                running[remote.remote(spec, fn, items[i], self.env())] = i
            self.sweep.running = min(len(running), self.jobs)
            self.sweep.show()
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                i = running.pop(ref)
                try:
                    value, work = ray.get(ref)
                except ray.exceptions.RayTaskError as e:
                    cause = e.cause if isinstance(getattr(e, "cause", None), BaseException) else e
                    ended(i, error=cause)
                except ray.exceptions.RayError as e:  # the worker died, the node went away
                    ended(i, error=RuntimeError(f"{type(e).__name__}: {e}"))
                else:
                    ended(i, value, work=work)
        self.sweep.running = 0

    def close(self) -> None:
        super().close()
        if self.remote is not None:
            import ray

            ray.shutdown()
            self.remote = None


def cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def parse(executor: str, jobs: int | None) -> Executor:
    """The executor a command line names (``UsageError`` for anything else)."""
    if jobs is not None and jobs < 1:
        raise UsageError(f"--jobs {jobs}: at least 1")
    if executor == "serial":
        if jobs not in (None, 1):
            raise UsageError(f"--jobs {jobs}: only with --executor local (serial runs one unit at a time)")
        return Executor()
    if executor == "local":
        n = cores() if jobs is None else jobs
        return Executor() if n == 1 else Local(n)
    if executor == "ray" or executor.startswith("ray:"):
        if jobs is not None:
            raise UsageError(f"--jobs {jobs}: not with --executor ray (Ray runs one unit per CPU of the cluster)")
        address = executor[4:] or None
        if executor.startswith("ray:") and not address:
            raise UsageError("--executor ray: no address after 'ray:' (ray, ray:auto, ray:HOST:PORT or ray:ray://HOST:PORT)")
        return Ray(address)
    raise UsageError(f"--executor {executor!r}: one of serial, local, ray, ray:ADDRESS")


def log_start(ex: Executor) -> None:
    if ex.name == "local":
        log(f"executor local: {ex.jobs} worker processes")
    elif ex.name == "ray":
        log(f"executor ray: {ex.address or 'a new local cluster'}")
