"""Helpers to run the real ``physical`` and ``twin`` processes on a free loopback port."""

from __future__ import annotations

import json
import os
import secrets
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
KEY = "hex:" + secrets.token_hex(32)

TEST_SCENARIO = """
[scenario]
extends = "{base}"
name = "live-test"
fleet = "{fleet}"

[live]
historical_flights = 12
report_interval_s = 120.0
actuation_timeout_s = 30.0
hindsight_demos = true
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_scenario(tmp: Path, fleet: str = "test", extra: str = "", name: str = "s.toml") -> Path:
    p = tmp / name
    p.write_text(TEST_SCENARIO.format(base=ROOT / "scenarios" / "paper.toml", fleet=fleet) + extra)
    return p


def env(key: str = KEY) -> dict:
    e = dict(os.environ)
    e["DRONETWIN_KEY"] = key
    e["OMP_NUM_THREADS"] = "1"
    e["PYTHONUNBUFFERED"] = "1"
    return e


class Proc:
    """A subprocess whose output lines are collected; ``wait_for(text)`` blocks until a line has it."""

    def __init__(self, args: list[str], environ: dict, cwd: Path = ROOT):
        self.p = subprocess.Popen([sys.executable, "-m", *args], cwd=cwd, env=environ, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, bufsize=1)
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._th = threading.Thread(target=self._read, daemon=True)
        self._th.start()

    def _read(self):
        for line in self.p.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_for(self, text: str, timeout: float = 120.0, start: int = 0) -> str:
        deadline = time.monotonic() + timeout
        with self._cond:
            i = start
            while True:
                while i < len(self.lines):
                    if text in self.lines[i]:
                        return self.lines[i]
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or (self.p.poll() is not None and i >= len(self.lines)):
                    raise AssertionError(f"{text!r} not seen; output:\n" + "\n".join(self.lines[-40:]))
                self._cond.wait(min(left, 0.2))

    def count(self, text: str) -> int:
        with self._cond:
            return sum(text in l for l in self.lines)

    def wait(self, timeout: float = 400.0) -> int:
        rc = self.p.wait(timeout)
        self._th.join(5)
        return rc

    def stop(self):
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(30)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)


def twin(scenario: Path, state: Path, port: int, environ: dict, *extra: str) -> Proc:
    return Proc(["twin.cli", "--scenario", str(scenario), "--state", str(state), "--connect",
                 f"tcp/127.0.0.1:{port}", "--steps-per-epoch", "300", "--train-worlds", "64", "--warmup-epochs", "4",
                 "--min-demos", "4", "--train-every", "3600", *extra], environ)


def physical(scenario: Path, out: Path, port: int, environ: dict, flights: int, *extra: str) -> Proc:
    return Proc(["physical.cli", "--scenario", str(scenario), "--listen", f"tcp/127.0.0.1:{port}", "--out", str(out),
                 "--flights", str(flights), "--wait-twin", "60", *extra], environ)


def flights(out: Path) -> list[dict]:
    return [json.loads(l) for l in (out / "flights.jsonl").read_text().splitlines() if l.strip()]


def trajectory(out: Path) -> list:
    return [(f["world_seed"], f["utility"], [(d["action"], d["source"], round(d["t"], 6)) for d in f["decisions"]])
            for f in flights(out)]
