"""Every command README.md and docs/live.md show, run verbatim against a live system.

The commands are read from the documents' code blocks, so a change to the docs is a change to
these tests.  Only placeholders the docs name are substituted (``PORT``, ``HOST_A``, the
listen-everywhere address of a router) and ``.venv/bin/`` becomes this interpreter's bin
directory; the fixed port the hand-run commands use by default comes from
``DRONETWIN_ENDPOINT``, set to a free port as a user sharing a machine would.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.live_fixtures import ROOT, Proc, free_port

BIN = Path(sys.executable).parent


def code_blocks(path: Path) -> list[str]:
    return re.findall(r"```[a-z0-9]*\n(.*?)```", path.read_text(), re.S)


def commands(path: Path, prefix: str = ".venv/bin/") -> list[str]:
    """The command lines of a document's code blocks (comments after `#` dropped)."""
    out = []
    for block in code_blocks(path):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if line.startswith(prefix):
                out.append(line)
    return out


def argv(line: str, **subst: str) -> list[str]:
    for k, v in subst.items():
        line = line.replace(k, v)
    return [a.replace(".venv/bin/", f"{BIN}/") if i == 0 else a for i, a in enumerate(shlex.split(line))]


def test_readme_shows_the_live_commands_and_their_output():
    cmds = commands(ROOT / "README.md")
    kinds = [c.split()[1:3] for c in cmds if c.startswith(".venv/bin/bridge")]
    for want in (["watch", "'dronetwin/**/actuation'"], ["fault", "set"], ["fault", "clear"], ["stats", "--connect"]):
        assert want in kinds, (want, kinds)


def _wait_flight(demo: Proc, start: int, pred, timeout: float = 300.0) -> tuple[int, str]:
    """The first demo flight line after line ``start`` for which ``pred(line)`` holds."""
    deadline = time.monotonic() + timeout
    i = start
    while time.monotonic() < deadline:
        lines = list(demo.lines)
        while i < len(lines):
            if "physical: flight " in lines[i] and pred(lines[i]):
                return i, lines[i]
            i += 1
        if demo.p.poll() is not None:
            break
        time.sleep(0.2)
    raise AssertionError("no such flight; demo output:\n" + "\n".join(demo.lines[-30:]))


def test_readme_bridge_commands_verbatim_against_the_demo(tmp_path):
    """A fresh user's first ten minutes: the demo runs; in another terminal the README's commands,
    as written (with the demo's port), watch the twin's actuations, partition the `air` link (every
    endpoint of both processes acknowledges, and the DBS falls back), clear it (the DBS follows the
    twin again) and read every endpoint's counters."""
    port = free_port()
    ep = {"PORT": str(port)}
    bridge = {c.split()[1] + (" " + c.split()[2] if c.split()[1] == "fault" else ""): c
              for c in commands(ROOT / "README.md") if c.startswith(".venv/bin/bridge") and "PORT" in c}
    assert set(bridge) == {"watch", "fault set", "fault clear", "stats"}, bridge
    # the tools find a demo's keys in runs/live/keys; this one's are elsewhere, named as a user would
    environ = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1", DRONETWIN_KEYS=str(tmp_path / "live" / "keys"))
    demo = Proc(["experiments.live", "--port", str(port), "--out", str(tmp_path / "live"), "--flights", "200",
                 "--historical", "12", "--warmup-epochs", "4", "--steps-per-epoch", "300", "--train-worlds", "64",
                 "--train-every", "100000"], environ)
    watch = None
    try:
        line = demo.wait_for("zenoh on tcp/127.0.0.1:", timeout=60)
        assert f":{port}," in line
        demo.wait_for("run the demo with --view 8765", timeout=30)  # the last line of the block it prints
        printed = "\n".join(demo.lines).replace(".venv/bin/bridge", "bridge").replace(f"{BIN}/bridge", "bridge")
        for cmd in bridge.values():  # the demo prints the README's commands with its port (and its keys)
            assert cmd.replace(".venv/bin/bridge", "bridge").replace("PORT", str(port)) in printed
        record = [c for c in commands(ROOT / "docs" / "live.md") if c.startswith(".venv/bin/bridge record ")]
        assert len(record) == 1  # and the recorder docs/live.md shows (tests/test_record.py runs it)
        assert record[0].replace(".venv/bin/bridge", "bridge").replace("PORT", str(port)) in printed, printed
        assert "run the demo with --view 8765" in printed
        _, first = _wait_flight(demo, 0, lambda l: " twin 0 " not in l)  # the DBS follows the twin

        watch = subprocess.Popen(argv(bridge["watch"], **ep), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True)
        got = watch.stdout.readline()
        assert "actuation" in got and "src=twin" in got and "next_node=" in got, got + watch.stderr.read()
        watch.terminate()
        watch.wait(30)

        r = subprocess.run(argv(bridge["fault set"], **ep), capture_output=True, text=True, timeout=60, env=environ)
        assert r.returncode == 0, r.stdout + r.stderr
        acked = {l.split()[0] for l in r.stdout.splitlines() if " ok " in l}
        assert acked == {"physical/air/up", "physical/air/down", "twin/air/up", "twin/air/down"}, r.stdout
        assert "4 endpoint(s) acknowledged" in r.stdout
        n = len(demo.lines)
        # the flight under way may still have had its actuations; a whole later one falls back
        i, part = _wait_flight(demo, n, lambda l: " twin 0 onboard " in l and " onboard 0 " not in l)

        r = subprocess.run(argv(bridge["fault clear"], **ep), capture_output=True, text=True, timeout=60, env=environ)
        assert r.returncode == 0 and "4 endpoint(s) acknowledged" in r.stdout, r.stdout + r.stderr
        _wait_flight(demo, len(demo.lines), lambda l: " twin 0 " not in l)  # follows the twin again

        r = subprocess.run(argv(bridge["stats"], **ep), capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        rows = {l.split()[0] for l in r.stdout.splitlines()[1:] if "/" in l.split()[0]}
        assert {"physical/air/up", "physical/air/down", "physical/sensing/up", "physical/backhaul/up",
                "twin/air/up", "twin/air/down", "twin/backhaul/up"} <= rows, r.stdout
    finally:
        if watch is not None and watch.poll() is None:
            watch.kill()
        demo.p.send_signal(signal.SIGTERM)  # the launcher stops both processes
        try:
            demo.p.wait(60)
        except subprocess.TimeoutExpired:
            demo.p.kill()
    assert demo.p.returncode is not None


def test_the_demo_runs_to_its_summary(tmp_path):
    """The main job at a small size: both processes, flights that follow the twin, the table and
    the summary line, exit 0."""
    r = subprocess.run([sys.executable, "-m", "experiments.live", "--out", str(tmp_path / "live"), "--flights", "2",
                        "--historical", "8", "--warmup-epochs", "2", "--steps-per-epoch", "200", "--train-worlds",
                        "32", "--train-every", "100000", "--quiet"], cwd=ROOT, capture_output=True, text=True, timeout=400,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    assert "summary: 2 flights" in r.stdout and "decisions from the twin" in r.stdout, r.stdout[-2000:]


def test_a_partition_that_keeps_the_twin_from_training_is_said_plainly(tmp_path):
    """The air link partitioned from the start (a scenario's ``[links.air] loss = 1``), so no
    demonstration reaches the twin: the twin says it never trained and what it got, and the demo's
    summary says so (no demonstrations, 0 epochs, every decision onboard, and that too few reached
    it); off a terminal no progress bar is drawn and no training line is printed, the flight lines
    are."""
    sc = tmp_path / "cut.toml"
    sc.write_text(f'[scenario]\nextends = "{ROOT / "scenarios" / "paper.toml"}"\n\n[links.air]\nloss = 1.0\n')
    out = tmp_path / "live"
    demo = Proc(["experiments.live", "--scenario", str(sc), "--out", str(out), "--flights", "2", "--historical", "8",
                 "--warmup-epochs", "2", "--steps-per-epoch", "200", "--train-worlds", "32"],
                dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1"))
    try:
        assert demo.wait(400) == 0, "\n".join(demo.lines[-30:])
    finally:
        demo.stop()
    text = "\n".join(demo.lines)
    assert "twin: never trained: 0 demonstrations arrived (8 needed" in text, text[-3000:]
    assert ("summary: twin never trained: 0 demonstrations, 0 epochs; every decision onboard (too few "
            "demonstrations reached it: was the air link partitioned?)") in text, text[-3000:]
    assert demo.count("physical: flight ") == 2 and demo.count("twin: epoch") == 0
    assert "refused {" not in text  # the twin's stop line, shortened


@pytest.fixture
def user_dir(tmp_path):
    """A directory laid out like the repository root for the docs' relative paths."""
    (tmp_path / "scenarios").symlink_to(ROOT / "scenarios")
    (tmp_path / ".venv").mkdir()
    (tmp_path / ".venv" / "bin").symlink_to(BIN)
    return tmp_path


def _run_block(lines: list[str], cwd: Path, environ: dict, subst: dict, timeout: float = 400.0) -> list:
    """Run a block of documented commands in order: a line ending in `&` in the background, the
    others to completion.  Returns the background processes (still running)."""
    bg = []
    for line in lines:
        background = line.endswith("&")
        args = argv(line.rstrip("&").strip(), **subst)
        if background:
            bg.append(subprocess.Popen(args, cwd=cwd, env=environ, stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True))
        else:
            r = subprocess.run(args, cwd=cwd, env=environ, capture_output=True, text=True, timeout=timeout)
            assert r.returncode == 0, (line, r.stdout[-3000:], r.stderr[-3000:])
    return bg


def _stop(procs) -> list[str]:
    out = []
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        try:
            out.append(p.communicate(timeout=60)[0])
        except subprocess.TimeoutExpired:
            p.kill()
            out.append(p.communicate()[0])
    return out


def test_readme_hand_run_verbatim(user_dir):
    """The README's by-hand run: a key, the twin in the background, the physical process in front;
    the DBS follows the twin."""
    block = [c for c in commands(ROOT / "README.md") if "keys new" in c or c.startswith((".venv/bin/twin",
                                                                                          ".venv/bin/physical"))]
    assert [c.split()[0] for c in block] == [".venv/bin/bridge", ".venv/bin/twin", ".venv/bin/physical"], block
    environ = dict(os.environ, OMP_NUM_THREADS="1", DRONETWIN_ENDPOINT=f"tcp/127.0.0.1:{free_port()}")
    environ.pop("DRONETWIN_KEY", None)
    bg = _run_block(block, user_dir, environ, {})
    twin_out = _stop(bg)[0]
    flights = (user_dir / "runs" / "physical" / "flights.jsonl").read_text().splitlines()
    assert len(flights) == 2
    assert any('"twin": 0' not in f for f in flights), twin_out[-2000:]
    made = sorted(p.name for p in (user_dir / "runs" / "keys").iterdir())
    assert made == ["operator.key", "physical.key", "sensing.key", "twin.key"], made
    assert all((user_dir / "runs" / "keys" / n).stat().st_mode & 0o777 == 0o600 for n in made)


def test_two_host_run_through_a_standalone_router(user_dir):
    """docs/live.md's run over several hosts: a router process, then the physical process and the
    twin each connecting to it (three processes; the two sessions that fly share none); here every
    host is loopback."""
    block = [c for c in commands(ROOT / "docs" / "live.md") if "HOST_A" in c or "bridge router" in c
             or "keys new" in c]
    assert any("bridge router" in c for c in block) and sum("HOST_A" in c for c in block) >= 2, block
    port = free_port()
    subst = {"tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{port}", "HOST_A:7447": f"127.0.0.1:{port}"}
    environ = dict(os.environ, OMP_NUM_THREADS="1")
    environ.pop("DRONETWIN_KEY", None)
    router_line = [c for c in block if "bridge router" in c]
    router = subprocess.Popen(argv(router_line[0].rstrip("&").strip(), **subst), cwd=user_dir, env=environ,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "listening on" in router.stdout.readline()
        bg = _run_block([c for c in block if c not in router_line], user_dir, environ, subst)
        _stop(bg)
    finally:
        _stop([router])
    flights = (user_dir / "runs" / "physical" / "flights.jsonl").read_text().splitlines()
    assert flights and any('"twin": 0' not in f for f in flights)


def test_docs_live_fleet_commands_verbatim():
    """docs/live.md's fleet: the launcher on scenarios/fleet.toml as written; meanwhile DBS 1's
    link is cut (every endpoint of its link acknowledges, none of DBS 0's): a later flight has DBS
    1 on its onboard controller and DBS 0 on the twin; cleared, DBS 1 follows the twin again."""
    import json

    block = [c for c in commands(ROOT / "docs" / "live.md") if "fleet" in c]
    assert [c.split()[1] if "bridge" in c else "launcher" for c in block] == ["launcher", "fault", "fault"], block
    launch, cut, heal = block
    out = ROOT / "runs" / "fleet"
    environ = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    demo = subprocess.Popen(argv(launch), cwd=ROOT, env=environ, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    lines: list[str] = []

    def read():
        for line in demo.stdout:
            lines.append(line.rstrip("\n"))

    import threading

    th = threading.Thread(target=read, daemon=True)
    th.start()

    def flights() -> list[dict]:
        p = out / "physical" / "flights.jsonl"
        return [json.loads(l) for l in p.read_text().splitlines() if l.strip()] if p.is_file() else []

    def wait(pred, what: str, timeout: float = 300.0) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for i, f in enumerate(flights()):
                if pred(i, f):
                    return i
            if demo.poll() is not None:
                break
            time.sleep(0.2)
        raise AssertionError(f"no flight {what}; output:\n" + "\n".join(lines[-30:]))

    def sources(f: dict, d: int) -> set:
        return {x["source"] for x in f["decisions"] if x["dbs"] == d}

    try:
        deadline = time.monotonic() + 60
        while not any("zenoh on tcp/127.0.0.1:" in l for l in lines) and time.monotonic() < deadline:
            time.sleep(0.1)
        port = next(l for l in lines if "zenoh on tcp/127.0.0.1:" in l).split("tcp/127.0.0.1:")[1].split(",")[0]
        wait(lambda i, f: sources(f, 1) == {"twin"}, "with DBS 1 on the twin")
        r = subprocess.run(argv(cut, PORT=port), cwd=ROOT, capture_output=True, text=True, timeout=60, env=environ)
        assert r.returncode == 0, r.stdout + r.stderr
        acked = {l.split()[0] for l in r.stdout.splitlines() if " ok " in l}
        assert acked == {"physical/air.1/up", "physical/air.1/down", "twin/air.1/up", "twin/air.1/down"}, r.stdout
        after = len(flights()) + 1  # the flight under way may have had its actuations
        cut_at = wait(lambda i, f: i >= after and sources(f, 1) == {"onboard"}, "with DBS 1 fallen back")
        assert sources(flights()[cut_at], 0) == {"twin"}  # DBS 0's link was not touched
        r = subprocess.run(argv(heal, PORT=port), cwd=ROOT, capture_output=True, text=True, timeout=60, env=environ)
        assert r.returncode == 0 and "4 endpoint(s) acknowledged" in r.stdout, r.stdout + r.stderr
        assert demo.wait(300) == 0, "\n".join(lines[-30:])
        th.join(10)
        fs = flights()
        assert len(fs) == 8 and sources(fs[-1], 1) == {"twin"}, [sorted(sources(f, 1)) for f in fs]
        assert any(l.startswith("summary: 8 flights of 2 DBSs") for l in lines), lines[-5:]
    finally:
        if demo.poll() is None:
            demo.send_signal(signal.SIGTERM)
            try:
                demo.wait(60)
            except subprocess.TimeoutExpired:
                demo.kill()
