"""What every experiment shares: where the project is, one-line usage errors, log lines and
progress bars on stderr, the count of work actually done, free loopback ports, the run's key, and
JSON written atomically."""

from __future__ import annotations

import json
import os
import secrets
import socket
import sys
import time
from pathlib import Path

NO_BARS_ENV = "DRONETWIN_NO_BARS"
"""Set in a sweep's worker processes: the sweep's own bar is the progress (no bar per unit)."""


ROOT = Path(__file__).resolve().parent.parent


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


def write_json(path: Path, obj, **dumps) -> None:
    """Write ``obj`` as JSON atomically (a temporary file beside it, then renamed): a reader
    never sees a torn file, and a crash leaves the old one or none."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, **dumps))
    os.replace(tmp, path)


class Stopped(BaseException):
    """SIGTERM (or SIGINT) arrived: unwind, so the interrupted figure's time is kept and the
    processes started are stopped (a BaseException, so that no ``except Exception`` on the way
    turns it into another error)."""

    @property
    def exit_code(self) -> int:
        """The process's exit code for the signal: 143 for SIGTERM, 130 for SIGINT."""
        return 143 if str(self) == "SIGTERM" else 130


def stop_on_signals() -> dict:
    """SIGTERM and SIGINT end the run through the normal unwinding (sessions closed, processes
    stopped, the time spent on the interrupted figure added to ``wall_times.json``), also when
    the shell started it in the background with SIGINT ignored.  Only the first one: the
    unwinding is not cut short by a second.  Returns the handlers it replaced."""
    import signal

    def stop(signum, _frame):
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, signal.SIG_IGN)
        raise Stopped(signal.Signals(signum).name)

    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    for sig in previous:
        signal.signal(sig, stop)
    return previous


def restore_signals(previous: dict) -> None:
    import signal

    for sig, handler in previous.items():
        signal.signal(sig, handler)
