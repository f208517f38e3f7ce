"""The live system with real processes over zenoh on loopback: determinism, partition and
fallback, kill -9 and restart, forged actuations.  Each test uses its own free port."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import msgpack
import pytest

from tests.live_fixtures import ROOT, env, flights, free_port, physical, trajectory, twin, write_scenario


def _run(tmp, name, n_flights=3, forger=None):
    sc = write_scenario(tmp, fleet=f"f{name}", name=f"{name}.toml")
    port = free_port()
    e = env()
    tw = twin(sc, tmp / name / "twin", port, e)
    ph = physical(sc, tmp / name / "phys", port, e, n_flights)
    try:
        if forger is not None:
            forger(port, f"f{name}", ph)
        assert ph.wait() == 0, "\n".join(ph.lines[-30:])
    finally:
        ph.stop()
        tw.stop()
    return tmp / name / "phys", ph, tw


def _forge(port, fleet, ph):
    """A third zenoh session: captures a real actuation and replays it, and sends one signed with
    the wrong key."""
    ph.wait_for("listening on", timeout=60)
    code = f"""
import time, dataclasses, zenoh, sys
sys.path.insert(0, {str(ROOT)!r})
from bridge.transport import ZenohTransport, zenoh_config
from bridge.messages import decode, encode, Actuation
from bridge.auth import SigningKey
from bridge import keys
got = []
with ZenohTransport(zenoh_config(connect=["tcp/127.0.0.1:{port}"], mode="client")) as t:
    t.subscribe(keys.actuation("{fleet}", 0), lambda k, p: got.append(p))
    deadline = time.time() + 90
    while not got and time.time() < deadline:
        time.sleep(0.01)
    if got:
        for _ in range(3):
            t.publish(keys.actuation("{fleet}", 0), got[0])           # replay of a genuine one
        msg = decode(got[0])
        bad = dataclasses.replace(msg, seq=msg.seq + 10**6, next_node=0)
        for _ in range(3):
            t.publish(keys.actuation("{fleet}", 0), encode(bad, SigningKey("twin", b"wrong-key-wrong-key-wrong-key!!!")))
        time.sleep(0.5)
    print("forged", len(got) > 0, flush=True)
"""
    _forge.proc = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=env(), stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True)


def test_same_seed_same_trajectories_and_forged_actuations_change_nothing(tmp_path):
    """Two lockstep runs with the same seeds, the second with a third zenoh session replaying a
    captured genuine actuation and sending one signed with the wrong key: identical trajectories
    (so the run is reproducible and the forgeries had no effect), every forgery counted."""
    clean, _, _ = _run(tmp_path, "clean")
    forged, ph, _ = _run(tmp_path, "forged", forger=_forge)
    out = _forge.proc.communicate(timeout=60)[0]
    assert "forged True" in out, out
    assert trajectory(forged) == trajectory(clean)
    fl = flights(clean)
    assert len(fl) == 3
    assert sum(f["twin"] for f in fl) > 0  # the DBS followed the twin
    for f in fl:  # every flight ends home within E and T
        assert f["energy_wh"] <= 100.0 + 1e-6 and f["duration_s"] <= 3600.0 + 1e-6
    auth = flights(forged)[-1]["auth"]
    # the replays are refused as replays, or as stale when the flight has moved on by more than
    # the age limit before they arrive (which of the two depends on how fast the run goes)
    assert auth["bad_tag"] >= 3 and auth["replay"] + auth["stale"] >= 3, auth
    clean_auth = flights(clean)[-1]["auth"]
    assert clean_auth["bad_tag"] == clean_auth["replay"] == clean_auth["stale"] == 0, clean_auth


def test_partition_falls_back_then_twin_resumes(tmp_path):
    sc = write_scenario(tmp_path, fleet="part")
    port = free_port()
    e = env()
    tw = twin(sc, tmp_path / "twin", port, e)
    ph = physical(sc, tmp_path / "phys", port, e, 7)
    bridge = [sys.executable, "-m", "bridge.cli"]
    conn = ["--connect", f"tcp/127.0.0.1:{port}", "--fleet", "part"]
    try:
        ph.wait_for("flight   1 ", timeout=400)
        r = subprocess.run([*bridge, "fault", "set", "air", "--loss", "1", *conn], cwd=ROOT, env=e,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        n_set = len(ph.lines)
        ph.wait_for("flight ", start=n_set, timeout=400)  # the flight in progress when the partition hit
        line = ph.wait_for("flight ", start=len(ph.lines), timeout=400)  # a whole flight partitioned
        r = subprocess.run([*bridge, "fault", "clear", "air", *conn], cwd=ROOT, env=e, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        assert ph.wait() == 0
    finally:
        ph.stop()
        tw.stop()
    fl = flights(tmp_path / "phys")
    assert len(fl) == 7
    part = [f for f in fl if f["twin"] == 0 and f["onboard"] > 0]
    assert part, [(f["flight"], f["twin"], f["onboard"]) for f in fl]
    for f in part:  # fell back after the actuation timeout and still came home
        ob = [d for d in f["decisions"] if d["source"] == "onboard"]
        assert all(d["waited"] <= 30.0 + 1e-6 for d in ob)
        assert f["energy_wh"] <= 100.0 + 1e-6
    first_part = fl.index(part[0])
    assert any(f["twin"] > 0 for f in fl[first_part + 1:]), "twin actuation did not resume after clear"
    assert any(f["twin"] > 0 for f in fl[:first_part])


def test_kill_twin_then_restart_reloads_everything_and_kill_physical(tmp_path):
    from twin.store import DemoStore

    sc = write_scenario(tmp_path, fleet="kill")
    port = free_port()
    e = env()
    state = tmp_path / "twin"
    tw = twin(sc, state, port, e, "--checkpoint-every", "2")
    # far more flights than the test will see: without the twin, lockstep flights go by in a tenth of a
    # second each, and a loaded machine may take a minute to restart the twin
    ph = physical(sc, tmp_path / "phys", port, e, 100_000)
    tw2 = None
    try:
        ph.wait_for("flight   1 ", timeout=400)
        tw.p.send_signal(signal.SIGKILL)
        tw.wait(30)
        ph.wait_for("twin disappeared", timeout=60)
        n_stored = len(DemoStore(state / "demos.bin").records)
        assert n_stored >= 12
        n_seen = len(ph.lines)
        ph.wait_for("flight ", start=n_seen, timeout=400)  # flying on without the twin
        tw2 = twin(sc, state, port, e, "--checkpoint-every", "2")
        line = tw2.wait_for("stored demonstrations reloaded", timeout=120)
        assert int(line.split("twin: ")[1].split()[0]) == n_stored  # every stored one, no more, no less
        tw2.wait_for("restored checkpoint at epoch", timeout=5)
        try:
            ph.wait_for("twin appeared", start=n_seen, timeout=120)
        except AssertionError as exc:  # say which side was slow or deaf
            raise AssertionError(f"{exc}\n--- restarted twin:\n" + "\n".join(tw2.lines[-20:])) from None
        n_back = max(i for i, l in enumerate(ph.lines) if "twin appeared" in l)
        # the twin is back: within the next three flights (however long a loaded machine takes to
        # fly them) one must follow its actuations; the first may be the one it joined midway
        resumed, start = [], n_back
        for _ in range(3):
            try:
                ph.wait_for("physical: flight", start=start, timeout=400)
            except AssertionError as exc:
                raise AssertionError(f"{exc}\n--- restarted twin:\n" + "\n".join(tw2.lines[-20:])) from None
            lines = list(ph.lines[n_back:])  # one snapshot
            done = [i for i, l in enumerate(lines) if "physical: flight" in l]
            start = n_back + done[-1] + 1
            resumed = [lines[i] for i in done if " twin 0 " not in lines[i]]
            if resumed:
                break
        assert resumed, "\n".join(ph.lines[-20:]) + "\n--- restarted twin:\n" + "\n".join(tw2.lines[-20:])
        # the physical process's hellos and token, already there when the twin came back, make it present
        try:
            tw2.wait_for("physical appeared", timeout=60)
        except AssertionError as exc:
            raise AssertionError(f"{exc}\n--- physical:\n" + "\n".join(ph.lines[-20:])) from None
        ph.p.send_signal(signal.SIGKILL)
        ph.wait(30)
        tw2.wait_for("physical disappeared", timeout=60)
        time.sleep(0.5)
        assert tw2.p.poll() is None  # the twin keeps running
    finally:
        ph.stop()
        tw.stop()
        if tw2 is not None:
            tw2.stop()
    fl = flights(tmp_path / "phys")  # fsync'd lines survive the kill
    assert any(f["twin"] > 0 for f in fl[:2])
    gone = [f for f in fl[2:] if f["twin"] == 0 and f["onboard"] > 0]
    assert gone  # kept flying on fallback while the twin was dead
    assert any(f["twin"] > 0 for f in fl[fl.index(gone[0]) + 1:]), [(f["flight"], f["twin"], f["onboard"]) for f in fl]


def test_realtime_clock_twin_actuates_and_clocks_agree(tmp_path):
    sc = write_scenario(tmp_path, fleet="rt")
    port = free_port()
    e = env()
    # at 200x the default actuation age limit (60 s) is 0.3 s of wall time: at 600x its 0.1 s was once
    # exceeded by the delivery of one actuation on a machine loaded by the rest of the suite
    tw = twin(sc, tmp_path / "twin", port, e, "--clock", "realtime", "--time-scale", "200")
    ph = physical(sc, tmp_path / "phys", port, e, 1, "--clock", "realtime", "--time-scale", "200")
    try:
        assert ph.wait() == 0, "\n".join(ph.lines[-20:])
    finally:
        ph.stop()
        tw.stop()
    fl = flights(tmp_path / "phys")
    assert fl[0]["twin"] > 0, fl[0]["decisions"]
    assert fl[0]["auth"]["stale"] == 0 and fl[0]["auth"]["accepted"] >= fl[0]["twin"]


def test_realtime_a_waiting_dbs_takes_an_actuation_when_it_arrives():
    """The realtime flight loop's wait (PhysicalProcess._advance) ends when an actuation comes in,
    not at the next event (up to live.max_step_s later: a twin's answer a moment late used to
    cost the DBS the whole actuation timeout); without a decision waiting it sleeps on."""
    import threading
    import time
    from types import SimpleNamespace

    from bridge.clock import RealtimeClock
    from physical.process import PhysicalProcess

    for wake in (True, False):
        me = SimpleNamespace(clock=RealtimeClock(time_scale=60.0), lockstep=None, _arrived=threading.Event(),
                             announcer=SimpleNamespace(publish=lambda: None),
                             sc=SimpleNamespace(live=SimpleNamespace(time_scale=60.0)))
        threading.Timer(0.2, me._arrived.set).start()  # an actuation, 12 scenario seconds in
        t0 = time.monotonic()
        PhysicalProcess._advance(me, me.clock.now() + 60.0, wake=wake)  # the next event a wall second away
        took = time.monotonic() - t0
        assert (0.15 <= took <= 0.6) if wake else took >= 0.95, (wake, took)
        assert not me._arrived.is_set()


def test_onboard_on_zero_delay_sensing_is_deterministic(tmp_path):
    """The DBS's own sensing loop goes through zenoh too: a decision waits for the reports it
    already put on the wire, so two runs decide alike even with a zero-delay link."""
    sc = write_scenario(tmp_path, fleet="det", extra="\n[links.sensing]\ndelay = 0.0\n")
    e = env()
    outs = []
    for name in ("a", "b"):
        port = free_port()
        ph = physical(sc, tmp_path / name, port, e, 6, "--wait-twin", "0", "--historical", "0")
        assert ph.wait() == 0, "\n".join(ph.lines[-20:])
        outs.append(trajectory(tmp_path / name))
    assert outs[0] == outs[1]
    assert all(src == "onboard" for _, _, ds in outs[0] for _, src, _ in ds)
    # no twin: the DBS does not wait for an actuation that nobody will send
    waits = [d["waited"] for f in flights(tmp_path / "a") for d in f["decisions"]]
    assert waits and max(waits) == 0.0, waits


def test_an_onboard_view_of_the_truth_decides_on_the_world_as_it_is(tmp_path):
    """``live.onboard_view = "truth"`` (the paper's full-knowledge PPO baseline): the onboard
    controller decides on the world itself, not on what its (here 15 min late) sensing link
    delivered, so a greedy DBS flies exactly greedy's flight on the truth of each world."""
    import numpy as np

    from physical.core import Batch, HOME, State, action_mask, evaluate_targets, step
    from physical.policies import greedy
    from physical.scenario import load
    from physical.world import View, make_world

    base = write_scenario(tmp_path, fleet="oracle", extra="\n[links.sensing]\ndelay = 900.0\n")
    sc = tmp_path / "oracle.toml"
    sc.write_text(f'[scenario]\nextends = "{base.name}"\n\n[live]\nonboard_view = "truth"\n')
    port = free_port()
    ph = physical(sc, tmp_path / "out", port, env(), 3, "--wait-twin", "0", "--historical", "0")
    assert ph.wait() == 0, "\n".join(ph.lines[-20:])
    s = load(sc)
    for f in flights(tmp_path / "out"):
        truth = Batch.stack([View.truth(make_world(s, f["world_seed"]))])
        st, acts = State.start([0], s.clusters.count), []
        while not st.done[0]:
            tg = evaluate_targets(truth, st)
            a = greedy(truth, st, tg, action_mask(tg))
            acts.append(int(a[0]))
            st, _, _ = step(truth, st, np.asarray(a), tg)
        assert [d["action"] for d in f["decisions"]] == acts
        assert all(d["perception_age"] == 0.0 and d["source"] == "onboard" for d in f["decisions"])
        assert acts[-1] == HOME
