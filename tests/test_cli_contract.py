"""What every command-line tool promises: help text on every option, one line and exit 2 on bad
input, a clear line and a way out for a missing peer or the other clock, zenoh config files
respected."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import pytest

from tests.live_fixtures import KEY, ROOT, Proc, env, free_port, write_scenario

PAPER = str(ROOT / "scenarios" / "paper.toml")


def _parsers():
    from bridge.cli import build_parser as bridge
    from experiments.__main__ import build_parser as experiments
    from experiments.live import build_parser as live
    from learning.cli import build_parser as learning
    from physical.cli import build_parser as physical
    from twin.cli import build_parser as twin

    return {"bridge": bridge(), "physical": physical(), "twin": twin(), "learning": learning(),
            "experiments": experiments(), "experiments.live": live()}


def _walk(parser: argparse.ArgumentParser, name: str):
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _walk(sub, f"{name} {sub_name}")


def test_every_option_of_every_tool_has_help():
    missing = []
    for tool, parser in _parsers().items():
        for name, p in _walk(parser, tool):
            for action in p._actions:
                if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
                    continue
                if not action.help:
                    missing.append(f"{name} {'/'.join(action.option_strings) or action.dest}")
    assert not missing, missing


def _cli(*args, environ=None, timeout=60):
    return subprocess.run([sys.executable, "-m", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=environ or env())


@pytest.mark.parametrize("args, text", [
    (("physical.cli", "--scenario", PAPER, "--flights", "-3"), "--flights: must be >= 0"),
    (("physical.cli", "--scenario", PAPER, "--wait-twin", "x"), "--wait-twin: expected a number"),
    (("physical.cli", "--scenario", PAPER, "--onboard", str(ROOT / "README.md")), "not a TorchScript policy"),
    (("physical.cli", "--scenario", PAPER, "--onboard", "/nonexistent.pt"), "no such policy file"),
    (("physical.cli", "--scenario", PAPER, "--bogus"), "unrecognized arguments"),
    (("twin.cli", "--scenario", PAPER, "--steps-per-epoch", "0"), "--steps-per-epoch: must be >= 1"),
    (("twin.cli", "--scenario", PAPER, "--demo-window", "-1"), "--demo-window: must be >= 0"),
    (("twin.cli", "--scenario", PAPER, "--cfg", "nocolon"), "--cfg expects PATH:JSON"),
    (("twin.cli", "--scenario", PAPER, "--zenoh-config", "/nonexistent.json5"), "zenoh config"),
    (("twin.cli", "--scenario", PAPER, "--policy", "planned", "--coordinate", "mirrored"),
     "--policy planned plans the whole fleet (it is --coordinate planned): not with --coordinate mirrored"),
    (("twin.cli", "--scenario", PAPER, "--policy", "planned", "--no-coordinate"), "not with --no-coordinate"),
    (("twin.cli", "--scenario", PAPER, "--policy", "bogus"), "--policy: invalid choice: 'bogus'"),
    (("bridge.cli", "fault", "set", "airr"), "unknown link 'airr' (did you mean 'air'?"),
    (("bridge.cli", "stats", "--scenario", "/nonexistent.toml"), "/nonexistent.toml: no such file"),
    (("experiments.live", "--flights", "0"), "--flights: must be >= 1"),
])
def test_bad_input_is_one_line_and_exit_2(args, text):
    r = _cli(*args)
    assert r.returncode == 2, (args, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and text in lines[0] and "Traceback" not in r.stderr, r.stderr


def test_check_validates_the_key(tmp_path):
    """--check says ok only for a key a run would accept; none at all is noted, not an error."""
    short = dict(env(), DRONETWIN_KEY="short")
    r = _cli("physical.cli", "--scenario", PAPER, "--check", environ=short)
    assert r.returncode == 2 and "DRONETWIN_KEY" in r.stderr and "at least 16 bytes" in r.stderr, r.stderr
    none = env()
    none.pop("DRONETWIN_KEY")
    r = _cli("physical.cli", "--scenario", PAPER, "--check", environ=none)
    assert r.returncode == 0 and "none given yet" in r.stdout, r.stdout + r.stderr
    made = _cli("bridge.cli", "keys", "new", str(tmp_path / "k"))
    assert made.returncode == 0 and (tmp_path / "k" / "physical.key").is_file()
    r = _cli("physical.cli", "--scenario", PAPER, "--check", "--keys", str(tmp_path / "k"), environ=none)
    assert r.returncode == 0 and "authentication keys: ok" in r.stdout
    again = _cli("bridge.cli", "keys", "new", str(tmp_path / "k"))
    assert again.returncode == 2 and "already there" in again.stderr


def test_twin_with_nothing_to_connect_to_says_what_to_start(tmp_path):
    port = free_port()
    t0 = time.monotonic()
    r = _cli("twin.cli", "--scenario", PAPER, "--state", str(tmp_path / "t"), "--connect",
             f"tcp/127.0.0.1:{port}", "--wait-physical", "2")
    assert r.returncode == 1, r.stdout + r.stderr
    assert time.monotonic() - t0 < 40
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"tcp/127.0.0.1:{port}" in lines[0] and "start the physical process" in lines[0]
    assert "serving" not in r.stdout


def test_twin_on_the_other_clock_says_so_and_the_run_goes_on(tmp_path):
    """physical lockstep, twin realtime: the twin sees lockstep ticks, says in one line how to fix
    it and exits 2; the physical process stops waiting for it and flies its flights."""
    sc = write_scenario(tmp_path, fleet="clk")
    port = free_port()
    e = env()
    ph = Proc(["physical.cli", "--scenario", str(sc), "--listen", f"tcp/127.0.0.1:{port}", "--out",
               str(tmp_path / "phys"), "--flights", "2", "--historical", "4", "--wait-twin", "60"], e)
    try:
        r = _cli("twin.cli", "--scenario", str(sc), "--state", str(tmp_path / "twin"), "--connect",
                 f"tcp/127.0.0.1:{port}", "--clock", "realtime", "--min-demos", "4", environ=e, timeout=120)
        assert r.returncode == 2, r.stdout + r.stderr
        assert "restart this one with --clock lockstep" in r.stderr and len(r.stderr.strip().splitlines()) == 1
        assert ph.wait(300) == 0, "\n".join(ph.lines[-20:])
    finally:
        ph.stop()
    assert ph.count("physical: flight ") == 2


def test_zenoh_config_file_is_respected_and_arguments_win(tmp_path):
    """The user's file decides wherever it speaks (mode, multicast scouting, listen endpoints);
    the project's defaults fill only its silences; explicit arguments win over both.  (No session
    is opened with multicast on: this machine's tests talk on loopback only.)"""
    from bridge.transport import effective, zenoh_config

    f = tmp_path / "z.json5"
    f.write_text('{ mode: "peer", scouting: { multicast: { enabled: true } }, '
                 'listen: { endpoints: ["tcp/127.0.0.1:7999"] }, connect: { timeout_ms: 1234 } }')
    c = zenoh_config(file=str(f), default_mode="client", defaults={"connect/timeout_ms": 5000,
                                                                    "connect/exit_on_failure": True})
    assert effective(c, "mode") == "peer"
    assert effective(c, "scouting/multicast/enabled") is True
    assert effective(c, "listen/endpoints") == ["tcp/127.0.0.1:7999"]
    assert effective(c, "connect/timeout_ms") == 1234
    assert effective(c, "connect/exit_on_failure") is True  # the file is silent there
    c = zenoh_config(file=str(f), mode="client", listen=["tcp/127.0.0.1:7998"], overrides={"connect/timeout_ms": 9})
    assert (effective(c, "mode"), effective(c, "listen/endpoints")) == ("client", ["tcp/127.0.0.1:7998"])
    assert effective(c, "connect/timeout_ms") == 9
    silent = tmp_path / "s.json5"
    silent.write_text("{ }")
    c = zenoh_config(file=str(silent), default_mode="client")
    assert effective(c, "scouting/multicast/enabled") is False and effective(c, "listen/endpoints") == []


def test_physical_listens_where_its_config_file_says(tmp_path):
    """A real session: `physical --zenoh-config` naming a listen endpoint (and no --listen) is
    reached there by `bridge stats`; the README's default endpoint is not used."""
    port = free_port()
    f = tmp_path / "phys.json5"
    f.write_text(json.dumps({"mode": "router", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                             "scouting": {"multicast": {"enabled": False}}}))
    sc = write_scenario(tmp_path, fleet="zcfg")
    ph = Proc(["physical.cli", "--scenario", str(sc), "--zenoh-config", str(f), "--out", str(tmp_path / "p"),
               "--flights", "100000", "--historical", "0", "--wait-twin", "0"], env())
    try:
        ph.wait_for("physical: flight ", timeout=120)
        r = _cli("bridge.cli", "stats", "air", "--scenario", str(sc), "--connect", f"tcp/127.0.0.1:{port}")
        assert r.returncode == 0 and "physical/air/up" in r.stdout, r.stdout + r.stderr
        # wrong fleet: nobody answers, and the tool names the fleet that is alive there
        r = _cli("bridge.cli", "stats", "air", "--fleet", "nope", "--connect", f"tcp/127.0.0.1:{port}")
        assert r.returncode == 1 and "live fleets: zcfg" in r.stderr and "--fleet zcfg" in r.stderr, r.stderr
        # every message the run sends decodes, the clock's too
        r = _cli("bridge.cli", "watch", "dronetwin/zcfg/**", "--count", "200", "--duration", "30", "--connect",
                 f"tcp/127.0.0.1:{port}")
        assert r.returncode == 0 and "undecodable" not in r.stdout and " clock_tick " in r.stdout, r.stdout
    finally:
        ph.stop()
