"""Run-time fault injection: control agent, control client, and the CLI as a subprocess."""

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from scipy import stats

from bridge import keys
from bridge.clock import ManualClock
from bridge.control import ControlAgent, ControlClient
from bridge.faults import LinkSpec
from bridge.link import FaultyLink
from bridge.messages import LinkControl, Stamper, Telemetry, encode
from bridge.transport import MemoryBus, MemoryTransport

from bridge_fixtures import wait_for, wait_routed, zenoh_pair

FLEET = "ctl"
KEY = keys.telemetry(FLEET, 0)
BRIDGE = [sys.executable, "-m", "bridge.cli"]


def tele(i):
    return Telemetry(dbs=0, flight=0, step=i, node=1, x=0.0, y=0.0, energy_used_j=1.0, energy_return_j=2.0)


def test_agent_set_clear_show_stats_in_memory():
    bus = MemoryBus()
    clock = ManualClock()
    up = FaultyLink("air", "up", LinkSpec(delay=1.0), clock, transport=MemoryTransport(bus))
    down = FaultyLink("air", "down", None, clock, transport=MemoryTransport(bus))
    other = FaultyLink("sensing", "up", None, clock, transport=MemoryTransport(bus))
    agent = ControlAgent(MemoryTransport(bus), FLEET, [up, down, other], endpoint="phys", clock=clock)
    client = ControlClient(MemoryTransport(bus), FLEET)
    acks = client.set("air", {"up": LinkSpec(loss=0.5)}, wait=0.2)
    assert [a.endpoint for a in acks] == ["phys/air/up"] and acks[0].spec == {"loss": 0.5}
    assert up.spec == LinkSpec(loss=0.5) and down.spec == LinkSpec() and other.spec == LinkSpec()
    acks = client.show("air", wait=0.2)
    assert {a.endpoint: a.spec_hash for a in acks} == {"phys/air/up": up.spec.spec_hash(),
                                                       "phys/air/down": LinkSpec().spec_hash()}
    acks = client.clear("air", wait=0.2)
    assert len(acks) == 2 and up.spec == LinkSpec(delay=1.0)  # baseline restored
    rows = client.stats("air", wait=0.2)
    assert {r.endpoint for r in rows} == {"phys/air/up", "phys/air/down"} and "sent" in rows[0].counters
    # a bad spec is refused, the old one stays, the ack says why
    acks = client.request("air", "set", {"up": {"los": 0.1}}, wait=0.2)
    assert "did you mean 'loss'" in acks[0].error and up.spec == LinkSpec(delay=1.0)
    acks = client.request("air", "set", {"sideways": {}}, wait=0.2)
    assert acks and all("unknown direction" in a.error for a in acks)
    # garbage and wrong-key control messages are counted, never raised
    MemoryTransport(bus).publish(keys.link_control(FLEET, "air"), b"\x00garbage")
    MemoryTransport(bus).publish(keys.link_control(FLEET, "sensing"), encode(LinkControl(link="air", spec={})))
    rej = agent.gate.rejected()
    assert rej["checksum"] + rej["schema"] == 1 and agent.counters["rejected"] >= 1
    agent.close()


def test_agent_with_keys_applies_only_the_operators_commands():
    """With a KeyRing, set / clear must carry the operator's tag (the twin's key, or none, is
    refused and counted); show / stats may come unsigned (they only read)."""
    from bridge.auth import KeyRing

    ring = KeyRing.from_secret(b"s" * 32)
    bus = MemoryBus()
    clock = ManualClock()
    up = FaultyLink("air", "up", None, clock, transport=MemoryTransport(bus))
    agent = ControlAgent(MemoryTransport(bus), FLEET, [up], endpoint="physical", clock=clock, keyring=ring)
    anyone = ControlClient(MemoryTransport(bus), FLEET)
    assert anyone.set("air", {"up": LinkSpec(loss=1.0)}, wait=0.2) == [] and up.spec == LinkSpec()
    assert [a.endpoint for a in anyone.show("air", wait=0.2)] == ["physical/air/up"]
    op = ControlClient(MemoryTransport(bus), FLEET, keyring=ring)
    assert [a.endpoint for a in op.set("air", {"up": LinkSpec(loss=1.0)}, wait=0.2)] == ["physical/air/up"]
    assert up.spec == LinkSpec(loss=1.0)
    twin_key = LinkControl(link="air", spec={"up": {}}, action="clear", src="twin", seq=10**15)
    MemoryTransport(bus).publish(keys.link_control(FLEET, "air"), encode(twin_key, ring.signer("twin")))
    assert up.spec == LinkSpec(loss=1.0)  # the twin's key is not the operator's
    assert agent.gate.rejected()["unsigned"] >= 1 and agent.gate.rejected()["unknown_key"] == 1
    agent.close()


def test_control_applies_within_100ms_over_zenoh():
    with zenoh_pair() as (a, b, endpoint):
        clock = ManualClock()
        link = FaultyLink("air", "down", None, clock, transport=a, endpoint="twin")
        agent = ControlAgent(a, FLEET, [link], endpoint="twin")
        client = ControlClient(b, FLEET)
        wait_routed(b, keys.link_control(FLEET, "air"))
        worst = 0.0
        for loss in (0.1, 0.2, 0.3):
            t0 = time.monotonic()
            acks = client.set("air", {"down": LinkSpec(loss=loss)}, wait=2.0, expect=1)
            worst = max(worst, time.monotonic() - t0)
            assert [x.endpoint for x in acks] == ["twin/air/down"] and link.spec.loss == loss
        assert worst < 0.1, worst
        agent.close()
        link.close()


@pytest.fixture(scope="module", autouse=True)
def operator_keys(tmp_path_factory):
    """The CLI signs fault set / clear with the operator's key, found through $DRONETWIN_KEYS."""
    from bridge.auth import new_keys

    d = new_keys(tmp_path_factory.mktemp("keys") / "k")
    os.environ["DRONETWIN_KEYS"] = str(d)
    yield d
    os.environ.pop("DRONETWIN_KEYS", None)


def _run(args, endpoint, timeout=30):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(BRIDGE + args + ["--connect", endpoint, "--fleet", FLEET], capture_output=True, text=True,
                          timeout=timeout, env=env)


@pytest.mark.timeout(120)
def test_cli_fault_set_changes_a_running_stream():
    with zenoh_pair() as (a, b, endpoint):
        clock = ManualClock()
        send = FaultyLink("air", "up", None, clock, rng_seed=3, transport=a, endpoint="phys")
        recv = FaultyLink("air", "up", None, clock, transport=b, endpoint="twin")
        agent = ControlAgent(a, FLEET, [send], endpoint="physical")
        got = []
        recv.subscribe(keys.telemetry(FLEET, "*"), lambda k, m: got.append(m))
        wait_routed(a, KEY)
        stamp = Stamper("phys", clock)
        stop = threading.Event()

        def stream():
            i = 0
            while not stop.is_set():
                send.send(KEY, stamp(tele(i)))
                i += 1
                stop.wait(0.0005)

        th = threading.Thread(target=stream)
        th.start()
        try:
            assert wait_for(lambda: len(got) > 200)
            assert send.stats()["dropped_loss"] == 0
            res = _run(["fault", "set", "air", "--loss", "0.5", "--direction", "up", "--expect", "1",
                        "--wait", "5"], endpoint)
            assert res.returncode == 0, res.stderr
            assert "physical/air/up" in res.stdout and "1 endpoint(s) acknowledged" in res.stdout
            assert send.spec.loss == 0.5
            base = send.stats()
            assert wait_for(lambda: send.stats()["sent"] - base["sent"] >= 2000, timeout=30)
            # statistics of the running stream changed: about half of the new messages are dropped
            after = send.stats()
            n = after["sent"] - base["sent"]
            lost = after["dropped_loss"] - base["dropped_loss"]
            assert stats.binomtest(lost, n, 0.5).pvalue > 0.001, (lost, n)
            # stats and show from the CLI see the same endpoint
            res = _run(["stats", "air", "--json", "--expect", "1", "--wait", "5"], endpoint)
            assert res.returncode == 0, res.stderr
            row = json.loads(res.stdout.splitlines()[0])
            assert row["endpoint"] == "physical/air/up" and row["dropped_loss"] >= lost
            res = _run(["fault", "show", "air", "--expect", "1", "--wait", "5"], endpoint)
            assert res.returncode == 0 and '"loss": 0.5' in res.stdout
            # a watcher in another process decodes the live stream
            res = _run(["watch", keys.telemetry(FLEET, "*"), "--json", "--count", "5", "--duration", "20"], endpoint)
            lines = [json.loads(x) for x in res.stdout.splitlines()]
            assert res.returncode == 0 and len(lines) == 5 and all(x["kind"] == "telemetry" for x in lines)
            res = _run(["fault", "clear", "air", "--expect", "1", "--wait", "5"], endpoint)
            assert res.returncode == 0 and send.spec == LinkSpec()
            base = send.stats()
            assert wait_for(lambda: send.stats()["sent"] - base["sent"] >= 500, timeout=30)
            assert send.stats()["dropped_loss"] == base["dropped_loss"]
        finally:
            stop.set()
            th.join()
            agent.close()
            send.close()
            recv.close()


def test_cli_reports_no_endpoint_and_bad_input():
    with zenoh_pair() as (a, b, endpoint):
        res = _run(["fault", "set", "air", "--loss", "0.1", "--wait", "0.3"], endpoint)
        assert res.returncode == 1 and "no endpoint" in res.stderr
    for args, text in [(["fault", "set", "air", "--loss", "1.5"], "--loss: must be a probability"),
                       (["fault", "set", "air", "--noise", "wind_x=1"], "did you mean 'wind_v'"),
                       (["fault", "set", "air", "--noise", "x"], "FIELD=SIGMA"),
                       (["fault", "set", "a/b"], "unknown link 'a/b'"),
                       (["fault", "set", "airr"], "unknown link 'airr' (did you mean 'air'?"),
                       (["fault", "set", "air", "--bogus"], "unrecognized arguments"),
                       (["fault", "set", "air", "--delay", "x"], "expected a number"),
                       (["watch"], "required"),
                       (["stats", "--wait", "-1"], "must be > 0")]:
        res = subprocess.run(BRIDGE + args, capture_output=True, text=True, timeout=30)
        assert res.returncode == 2, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1 and text in res.stderr and "Traceback" not in res.stderr


def test_help_for_every_subcommand():
    for args in ([], ["fault"], ["fault", "set"], ["fault", "clear"], ["fault", "show"], ["watch"], ["stats"]):
        res = subprocess.run(BRIDGE + args + ["--help"], capture_output=True, text=True, timeout=30)
        assert res.returncode == 0 and "usage: bridge" in res.stdout


def _operator_tag(ring):
    """What a ring's operator key makes of a fixed text: equal tags, the same key."""
    return ring.signer("operator").tag(b"which operator key")


def test_tools_find_keys_flag_then_environment_then_disk(tmp_path, monkeypatch):
    """The order a user expects: --keys DIR, then $DRONETWIN_KEYS, then $DRONETWIN_KEY, and only
    then a runs/live/keys an earlier demo left in the working directory."""
    from bridge.auth import KeyRing, new_keys
    from bridge.cli import build_parser, operator_keys, run_keys
    from bridge.errors import ConfigError

    made = subprocess.run(BRIDGE + ["keys", "new", "runs/live/keys"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=30, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert made.returncode == 0, made.stderr
    disk = KeyRing.from_dir(tmp_path / "runs" / "live" / "keys")
    flag, env_dir = new_keys(tmp_path / "flag"), new_keys(tmp_path / "env")
    secret = "hex:" + "5a" * 32
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("DRONETWIN_KEYS", str(env_dir))
    monkeypatch.setenv("DRONETWIN_KEY", secret)
    fault = ["fault", "set", "air", "--loss", "1"]

    def found(*extra):
        where, ring = run_keys(build_parser().parse_args(fault + list(extra)), ("operator",))
        assert ring is None or ring.source == where
        return where, ring

    where, ring = found("--keys", str(flag))
    assert where == f"--keys {flag}" and _operator_tag(ring) == _operator_tag(KeyRing.from_dir(flag))
    where, ring = found()
    assert where == f"$DRONETWIN_KEYS ({env_dir})" and _operator_tag(ring) == _operator_tag(KeyRing.from_dir(env_dir))
    monkeypatch.delenv("DRONETWIN_KEYS")
    where, ring = found()  # the user's own secret, not the demo's keys on disk
    assert where == "$DRONETWIN_KEY"
    assert _operator_tag(ring) == _operator_tag(KeyRing.from_secret(bytes.fromhex("5a" * 32)))
    assert _operator_tag(ring) != _operator_tag(disk)
    monkeypatch.delenv("DRONETWIN_KEY")
    where, ring = found()
    assert where == "runs/live/keys (found on disk)" and _operator_tag(ring) == _operator_tag(disk)
    # a source that is named but unusable is an error naming it, never passed over for the next one
    monkeypatch.setenv("DRONETWIN_KEYS", str(tmp_path / "nowhere"))
    with pytest.raises(ConfigError, match=r"^\$DRONETWIN_KEYS \(.*nowhere\): .*not a keys directory"):
        found()
    monkeypatch.delenv("DRONETWIN_KEYS")
    monkeypatch.setenv("DRONETWIN_KEY", "short")
    with pytest.raises(ConfigError, match=r"^\$DRONETWIN_KEY: .*at least 16 bytes"):
        found()
    monkeypatch.delenv("DRONETWIN_KEY")
    monkeypatch.chdir(flag)  # nothing named, nothing on disk
    assert found() == ("", None)
    with pytest.raises(ConfigError, match="pass --keys DIR"):
        operator_keys(build_parser().parse_args(fault))


@pytest.mark.timeout(120)
def test_cli_signs_with_the_named_key_and_an_unacknowledged_command_says_which(tmp_path):
    """A run on the single secret $DRONETWIN_KEY, in a directory where an earlier demo left
    runs/live/keys: `bridge fault set` signs with the user's secret and is applied; without the
    variable it signs with the keys on disk, which the run ignores, and the one line on stderr
    names that key and a key mismatch."""
    from bridge.auth import KeyRing

    secret = bytes(range(32))
    base = {k: v for k, v in os.environ.items() if k not in ("DRONETWIN_KEYS", "DRONETWIN_KEY")}
    base["OMP_NUM_THREADS"] = "1"
    made = subprocess.run(BRIDGE + ["keys", "new", "runs/live/keys"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=30, env=base)
    assert made.returncode == 0, made.stderr

    def run(args, endpoint, **environ):
        return subprocess.run(BRIDGE + args + ["--connect", endpoint, "--fleet", FLEET], cwd=tmp_path,
                              capture_output=True, text=True, timeout=60, env={**base, **environ})

    with zenoh_pair() as (a, b, endpoint):
        clock = ManualClock()
        link = FaultyLink("air", "up", None, clock, transport=a, endpoint="physical")
        agent = ControlAgent(a, FLEET, [link], endpoint="physical", clock=clock, keyring=KeyRing.from_secret(secret))
        try:
            user = {"DRONETWIN_KEY": "hex:" + secret.hex()}
            r = run(["fault", "set", "air", "--loss", "1", "--expect", "1", "--wait", "5"], endpoint, **user)
            assert r.returncode == 0 and "1 endpoint(s) acknowledged" in r.stdout, r.stdout + r.stderr
            assert link.spec == LinkSpec(loss=1.0)
            r = run(["fault", "clear", "air", "--wait", "1"], endpoint)  # signed with the keys on disk
            assert r.returncode == 1 and link.spec == LinkSpec(loss=1.0), r.stdout + r.stderr
            lines = r.stderr.strip().splitlines()
            assert len(lines) == 1 and "no endpoint of link 'air'" in lines[0], r.stderr
            assert "signed with the operator key from runs/live/keys (found on disk)" in lines[0], lines[0]
            assert "key mismatch" in lines[0] and "--keys DIR" in lines[0], lines[0]
            # the flag wins over the variable, and the message names it
            r = run(["fault", "clear", "air", "--keys", "runs/live/keys", "--wait", "1"], endpoint, **user)
            assert r.returncode == 1 and "operator key from --keys runs/live/keys," in r.stderr, r.stderr
            assert link.spec == LinkSpec(loss=1.0)
            # refused at the gate and counted (the client republishes until a reply or its --wait ends)
            assert agent.gate.rejected()["bad_tag"] >= 2
        finally:
            agent.close()
            link.close()
