"""A fleet, live: the physical process flies every DBS of the scenario's fleet in one world over
the same users, each on its own air link (``air.<id>``, keys ``dronetwin/<fleet>/dbs/<id>/...``);
one twin imitates each DBS from its own demonstrations and actuates each on its own link; a DBS
whose link is lost falls back alone."""

from __future__ import annotations

import time

import numpy as np
import pytest

from bridge import keys
from bridge.clock import ManualClock
from bridge.control import ControlAgent, ControlClient
from bridge.faults import LinkSpec
from bridge.link import FaultyLink
from bridge.transport import MemoryBus, MemoryTransport

from live_fixtures import KEY, ROOT, env, flights, free_port, physical, twin

FLEET_SCENARIO = """
[scenario]
extends = "{base}"
name = "fleet-live-test"
fleet = "{fleet}"

[live]
historical_flights = 8
report_interval_s = 120.0
actuation_timeout_s = 30.0
hindsight_demos = true
{extra}
"""


def fleet_scenario(tmp, fleet: str, extra: str = ""):
    p = tmp / "fleet.toml"
    p.write_text(FLEET_SCENARIO.format(base=ROOT / "scenarios" / "fleet.toml", fleet=fleet, extra=extra))
    return p


def replayed(sc, f: dict):
    """Each DBS's utility when the model's fleet (physical.fleet.fly) flies the clusters the
    live DBSs flew to, in the same world, and what it served."""
    from physical.core import Batch
    from physical.fleet import Fleet, Plans, fly
    from physical.world import View, make_world

    fleet = Fleet.from_scenario(sc, Batch.stack([View.truth(make_world(sc, f["world_seed"]))]))
    fl = fly(fleet, [Plans([[a - 1 for a in p["nodes"] if a > 0]]) for p in f["dbs"]])
    return fl.utilities(fleet)[:, 0], fl


def test_the_physical_process_flies_the_model_s_fleet(tmp_path):
    """No twin: each DBS decides on its own perception at once.  Every flight is the model's
    fleet flight of its clusters (the same utilities to 1e-6: arrivals in order, what one DBS
    served is gone for the other), no request is served twice, and the keys carry each DBS's id."""
    from physical.scenario import load

    sc_path = fleet_scenario(tmp_path, "fl0")
    out = tmp_path / "phys"
    p = physical(sc_path, out, free_port(), env(), 3, "--historical", "0", "--wait-twin", "0")
    try:
        assert p.wait(300) == 0, "\n".join(p.lines[-30:])
    finally:
        p.stop()
    sc = load(sc_path)
    fs = flights(out)
    assert len(fs) == 3
    twice = 0
    for f in fs:
        assert [d["dbs"] for d in f["dbs"]] == [0, 1]
        assert f["utility"] == pytest.approx(sum(d["utility"] for d in f["dbs"]), abs=2e-6)
        assert all(d["source"] == "onboard" and d["waited"] == 0 for d in f["decisions"])
        u, fl = replayed(sc, f)
        np.testing.assert_allclose([d["utility"] for d in f["dbs"]], u, atol=1e-6)
        assert (np.stack(fl.served_by).sum(axis=0) <= 1).all()
        assert f["twice"] == int(fl.twice()[0])
        twice += f["twice"]
        assert set(f["links"]) >= {"air.0/up", "air.0/down", "air.1/up", "air.1/down", "sensing/up", "backhaul/up"}
        assert f["links"]["air.1/up"]["sent"] > 0 and f["links"]["air.0/up"]["sent"] > 0
    # greedy DBSs on the same users do meet (the seeds are fixed): the interaction is exercised
    assert twice > 0


def test_a_dbs_that_loses_its_link_falls_back_alone(tmp_path):
    """The scenario loses every actuation on DBS 1's link only (``[links."air.1"]``): DBS 0 flies
    the twin's decisions, DBS 1 its onboard controller's, after the actuation timeout; the twin
    trained one learner per DBS, each on its own demonstrations."""
    sc_path = fleet_scenario(tmp_path, "fl1", '\n[links."air.1".down]\nloss = 1.0\n')
    port = free_port()
    e = env()
    tw = twin(sc_path, tmp_path / "twin", port, e)
    ph = physical(sc_path, tmp_path / "phys", port, e, 2)
    try:
        assert ph.wait(400) == 0, "\n".join(ph.lines[-30:])
    finally:
        ph.stop()
        tw.stop()
    fs = flights(tmp_path / "phys")
    assert len(fs) == 2
    for f in fs:
        by = {d: [x for x in f["decisions"] if x["dbs"] == d] for d in (0, 1)}
        assert by[0] and all(x["source"] == "twin" for x in by[0]), by[0]
        assert by[1] and all(x["source"] == "onboard" and x["waited"] >= 30.0 - 1e-6 for x in by[1]), by[1]
    # one learner per DBS, each with its own DBS's demonstrations only (8 historical, then 1 per flight)
    for d in (0, 1):
        recs = (tmp_path / "twin" / f"dbs{d}" / "metrics.csv").read_text().splitlines()
        assert len(recs) > 1
    assert any("DBS 1: epoch" in l for l in tw.lines) and any("DBS 0: epoch" in l for l in tw.lines)


def test_a_link_command_for_air_reaches_every_dbs_and_air_id_one():
    """``bridge fault set air`` sets every DBS's air link; ``air.1`` DBS 1's alone; a name outside
    the scheme is refused by the message's own check."""
    from bridge.messages import LinkControl, encode

    bus = MemoryBus()
    clock = ManualClock()
    links = {n: FaultyLink(n, "down", None, clock, transport=MemoryTransport(bus)) for n in ("air.0", "air.1")}
    agent = ControlAgent(MemoryTransport(bus), "cf", list(links.values()), endpoint="physical", clock=clock)
    client = ControlClient(MemoryTransport(bus), "cf")
    acks = client.set("air.1", {"down": LinkSpec(loss=1.0)}, wait=0.2)
    assert [a.endpoint for a in acks] == ["physical/air.1/down"]
    assert links["air.1"].spec == LinkSpec(loss=1.0) and links["air.0"].spec == LinkSpec()
    acks = client.set("air", {"down": LinkSpec(delay=2.0)}, wait=0.2)
    assert [a.endpoint for a in acks] == ["physical/air.0/down", "physical/air.1/down"]
    assert all(l.spec == LinkSpec(delay=2.0) for l in links.values())
    assert len(client.clear("air", wait=0.2)) == 2 and all(l.spec == LinkSpec() for l in links.values())
    for bad in ("air.01", "air.8", "air.x", "air."):
        assert not keys.is_link(bad)
        MemoryTransport(bus).publish(keys.link_control("cf", bad), encode(LinkControl(link=bad, spec={})))
    assert agent.gate.rejected()["invalid"] == 4
    agent.close()


def test_a_per_dbs_link_beyond_the_fleet_is_refused_naming_the_key(tmp_path):
    from physical.scenario import ScenarioError, load

    p = fleet_scenario(tmp_path, "fl2", '\n[links."air.2".down]\nloss = 1.0\n')
    with pytest.raises(ScenarioError, match=r'links\.air\.2: the fleet has 2 DBSs'):
        load(p)
    assert keys.air_link(0, 1) == "air" and keys.air_link(1, 3) == "air.1"
    one = tmp_path / "one.toml"  # a fleet of one has the link air only
    one.write_text(f'[scenario]\nextends = "{ROOT / "scenarios" / "paper.toml"}"\n[links."air.0".down]\nloss = 1.0\n')
    with pytest.raises(ScenarioError, match=r"links\.air\.0: a fleet of one has the link air only"):
        load(one)


def test_the_twin_coordinates_on_where_the_dbss_are_and_go_only(tmp_path, monkeypatch):
    """The twin's joint mirrored state: what another DBS served is reckoned from its telemetry
    (the visit it reported, flown in the mirror from its previous decision) and taken out of
    this DBS's state; the cluster another DBS was sent to and reaches first is out of its mask
    (claimed); nothing else (no intent is there to read: twin role).  Each DBS has its own
    learner, store and state directory; a telemetry on DBS 1's key that names DBS 0 is refused
    at DBS 1's gate."""
    import dataclasses

    from bridge.messages import RequestReport, Telemetry
    from learning.gail import GAILConfig
    from physical.core import evaluate_targets
    from physical.scenario import load
    from twin.process import TwinProcess

    monkeypatch.setenv("DRONETWIN_KEY", KEY)
    sc = load(fleet_scenario(tmp_path, "fl3"), role="twin")
    assert sc.intent is None
    cfg = GAILConfig()
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, steps_per_epoch=200, train_worlds=16))
    bus = MemoryBus()
    tw = TwinProcess(sc, MemoryTransport(bus), ManualClock(), tmp_path / "state", lockstep=False,
                     config=cfg, echo=lambda s: None)
    try:
        assert [L.index for L in tw.learners] == [0, 1] and tw.learners[1].trainer.dbs == 1
        assert [L.dir.name for L in tw.learners] == ["dbs0", "dbs1"]
        assert [L.up.name for L in tw.learners] == ["air.0", "air.1"]
        C = sc.clusters.count
        tel = lambda d, step, node, t: Telemetry(dbs=d, flight=0, step=step, node=node, x=0.0, y=0.0,  # noqa: E731
                                                 energy_used_j=0.0, energy_return_j=0.0, t_decide=t,
                                                 visited=[int(k == node - 1) for k in range(C)], served=[0.0] * C)
        t0 = tel(1, 0, 0, 0.0)  # DBS 1 at launch, from its corner
        arrive = float(evaluate_targets(tw.mirror.view(0, dbs=1), tw.mirror.predicted_state(t0)).arrive[0, 2])
        # cluster 2: two requests live when DBS 1 gets there, one long after it left
        tw.mirror.on_requests(RequestReport(cluster=2, users=[10, 11, 12], request_times=[arrive - 100.0,
                              arrive - 50.0, arrive + 5000.0], sizes_bits=[1e6] * 3, flight=0, t_local=0.0))
        t1 = tel(1, 1, 3, arrive + 60.0)  # it reports its arrival at cluster 2 (node 3)
        tw._on_telemetry(tw.learners[1])("k", t1)  # the launch telemetry comes late: nothing reckoned yet
        assert tw.coordinator.taken(0, 0) == set()
        tw._on_telemetry(tw.learners[1])("k", t0)
        assert tw.coordinator.taken(0, 0) == {(2, 10), (2, 11)} and tw.coordinator.taken(0, 1) == set()  # not DBS 1's own
        # DBS 0 decides with them gone: less to serve at cluster 2, the same elsewhere
        d0 = tel(0, 0, 0, 0.0)
        _, _, _, without = tw.mirror.decision(d0)
        _, _, _, with_taken = tw.mirror.decision(d0, tw.coordinator.taken(0, 0))
        assert with_taken.served[0, 2] == without.served[0, 2] - 2
        assert np.array_equal(np.delete(with_taken.served[0], 2), np.delete(without.served[0], 2))
        # the heading rule: the twin sent DBS 1 (step 1) on to cluster 3, there at 5000 s
        far = np.full(C, 1e9)
        tw.coordinator.heading[(0, 1)] = (3, 5000.0, 1)
        assert tw.coordinator.claimed(0, 0, far).tolist() == [False, False, False, True, False]
        near = far.copy()
        near[3] = 4000.0  # DBS 0 would be there first: not left to DBS 1
        assert not tw.coordinator.claimed(0, 0, near).any()
        assert not tw.coordinator.claimed(0, 0, far, now=6000.0).any()  # due already, no telemetry said so: not believed
        assert not tw.coordinator.claimed(0, 1, far).any() and not tw.coordinator.claimed(1, 0, far).any()  # its own; another flight
        tw._on_telemetry(tw.learners[1])("k", tel(1, 1, 3, arrive + 60.0))  # an older one: the heading stays
        assert tw.coordinator.claimed(0, 0, far)[3]
        tw._on_telemetry(tw.learners[1])("k", tel(1, 2, 4, 5100.0))  # the next one ends it
        assert not tw.coordinator.claimed(0, 0, far).any()
        tw.coordinator.forget_before(1)
        assert tw.coordinator.taken(0, 0) == set()
        # signed by the physical process, on DBS 1's key, but naming DBS 0: refused at the gate
        from bridge.auth import KeyRing, load_key
        from bridge.messages import Stamper, encode

        signer = KeyRing.from_secret(load_key(env="DRONETWIN_KEY")).signer("physical")
        crossed = Stamper("physical", ManualClock(), start=10**15)(tel(0, 5, 0, 0.0))
        MemoryTransport(bus).publish(keys.telemetry(sc.scenario.fleet, 1), encode(crossed, signer))
        ok = Stamper("physical", ManualClock(), start=10**15 + 7)(tel(1, 6, 0, 0.0))
        MemoryTransport(bus).publish(keys.telemetry(sc.scenario.fleet, 1), encode(ok, signer))
        gate = tw.learners[1].up.gate
        assert gate.rejected()["invalid"] == 1 and int(gate.counters["accepted"]) == 1
        assert (0, 5) not in tw.learners[0].pending and (0, 6) in tw.learners[1].pending
    finally:
        tw.close()


def test_the_fleet_experiment_runs_at_the_quick_size(tmp_path):
    """``python -m experiments fleet --quick``: every method on the same worlds per fleet size,
    the joint plan never below the independent plans, the twin's runs on the twin and the
    onboard ones on their PPOs, a figure, a report section with the aims; the realtime comparison
    on its run, and that comparison stopped from outside."""
    import json
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "experiments", "fleet", "--quick", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    nums = json.loads((out / "fleet" / "numbers.json").read_text())
    assert nums["sizes"] == [1, 2] and (out / "fleet" / "fleet.png").stat().st_size > 10_000
    rows = (out / "fleet" / "flights.csv").read_text().splitlines()[1:]
    assert len(rows) == 2 * len(nums["seeds"]) * 7 * nums["flights"]
    by = {}
    for row in rows:
        n, s, m, i, w, u = row.split(",")[:6]
        by.setdefault((n, s, i), {})[m] = (w, float(u))
    for per in by.values():
        assert len({w for w, _ in per.values()}) == 1  # one world for every method
        assert per["joint"][1] >= per["independent"][1] - 1e-9
    for n in ("1", "2"):
        assert nums["decisions"][f"{n}/twin"][0] > 0 and nums["decisions"][f"{n}/ppo"][0] == 0
        for m in ("joint", "independent"):  # a fleet of one: the plans are the solo optimum
            if n == "1":
                assert nums["over_joint"][n]["independent"][0] == pytest.approx(1.0)
    assert "2" in nums["aims"] and "## A fleet, live" in (out / "report.md").read_text()
    # the cause table: every cause and the live planned twin on the same worlds; with one DBS on
    # the truth and its true intent, the plan made at every decision is the joint (solo) plan
    assert sorted(nums["causes"]) == ["1", "2"]
    for n in ("1", "2"):
        assert set(nums["causes"][n]) == {"replanned", "replanned_inferred", "replanned_view",
                                          "replanned_view_inferred", "twin_planned", "live_over_offline"}
    assert nums["causes"]["1"]["replanned"][0] == pytest.approx(1.0)
    assert len(nums["inferred_weights"]) == 2 and max(nums["inferred_weights"][0]) == pytest.approx(1.0)
    assert "Where the planned twin loses, cause by cause" in (out / "report.md").read_text()
    # the same planned twin flown again in realtime on the run's first world, beside lockstep's
    rt = subprocess.run([sys.executable, "-m", "experiments.fleet_realtime", "--run", str(out), "--sizes", "2",
                         "--flights", "1", "--time-scale", "600"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert rt.returncode == 0, rt.stdout[-3000:] + rt.stderr[-3000:]
    got = json.loads((out / "fleet_realtime" / "realtime.json").read_text())["rows"]["2"]
    lock = [row.split(",") for row in rows if row.startswith("2,0,twin_planned,0,")][0]
    assert got["worlds"] == [int(lock[4])] and got["lockstep"] == [pytest.approx(float(lock[5]))]
    assert sum(got["sources"].values()) >= 2 and len(got["realtime"]) == 1
    assert got["realtime_over_lockstep"][0] == pytest.approx(got["realtime"][0] / got["lockstep"][0])
    again = subprocess.run([sys.executable, "-m", "experiments.fleet_realtime", "--run", str(out), "--sizes", "2",
                            "--kept"], cwd=ROOT, capture_output=True, text=True, timeout=120)  # nothing flown again
    assert again.returncode == 0, again.stderr
    assert json.loads((out / "fleet_realtime" / "realtime.json").read_text())["rows"]["2"] == got
    bad = subprocess.run([sys.executable, "-m", "experiments.fleet_realtime", "--run", str(tmp_path / "nope")],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "nope" in bad.stderr
    # stopped from outside while it flies: it exits 143 and leaves neither of its processes running
    stopped = tmp_path / "stopped"

    def children() -> dict[int, str]:
        found = {}
        for c in Path("/proc").glob("[0-9]*/cmdline"):
            try:
                line = c.read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if str(stopped) in line and "fleet_realtime" not in line:
                found[int(c.parent.name)] = line
        return found

    cmd = [sys.executable, "-m", "experiments.fleet_realtime", "--run", str(out), "--sizes", "2", "--flights", "1",
           "--out", str(stopped)]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while len(children()) < 2 and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.2)
        assert len(children()) == 2, children()
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=90) == 143
        left = children()
    finally:
        p.kill()
        for pid in children():  # none, unless the test fails
            os.kill(pid, signal.SIGKILL)
    assert left == {}


def test_physical_takes_one_onboard_policy_or_one_per_dbs(tmp_path):
    """``--onboard`` once for the whole fleet or once per DBS; another count is bad input (exit 2,
    one line naming the scenario's fleet.size)."""
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).parent / "physical")
    r = subprocess.run([exe, "--scenario", "scenarios/fleet.toml", "--onboard", "a.pt", "--onboard", "b.pt",
                        "--onboard", "c.pt"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "--onboard given 3 times: once, or once per DBS (scenarios/fleet.toml: fleet.size 2)" in r.stderr


def test_the_planned_twin_sends_each_dbs_where_the_fleet_s_plan_does(tmp_path, monkeypatch):
    """``twin --coordinate planned``: what each DBS has flown comes from its telemetry (the
    telemetry of step s reports its s-th visit; a lost one's visit takes its place from a later
    visited set) and the twin's heading at its last telemetry (not an older one's); no plan
    before every DBS has a demonstration; once they have, the actuation is the next hop of the
    fleet's plan on the mirror's view with the weights inferred from the learners'
    demonstrations only (the same plan made here from them); another DBS is done once sent home
    (until the twin sends it on), or when its heading's arrival and the wait for an answer are
    past; an unknown coordination is refused."""
    import dataclasses

    from bridge.messages import Telemetry
    from learning.gail import GAILConfig
    from physical.core import Batch
    from physical.fleet import Fleet, solve_best_response
    from physical.scenario import load
    from twin.fleet import fit_intent
    from twin.process import TwinProcess

    monkeypatch.setenv("DRONETWIN_KEY", KEY)
    sc = load(fleet_scenario(tmp_path, "fl4"), role="twin")
    cfg = GAILConfig()
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, steps_per_epoch=200, train_worlds=16))
    with pytest.raises(ValueError, match="coordinate: 'bogus'"):
        TwinProcess(sc, MemoryTransport(MemoryBus()), ManualClock(), tmp_path / "x", config=cfg, echo=lambda s: None,
                    coordinate="bogus")
    tw = TwinProcess(sc, MemoryTransport(MemoryBus()), ManualClock(), tmp_path / "state", lockstep=False, config=cfg,
                     echo=lambda s: None, coordinate="planned", min_epochs=0)
    try:
        C = sc.clusters.count
        tel = lambda d, step, node, t, visited: Telemetry(  # noqa: E731
            dbs=d, flight=0, step=step, node=node, x=0.0, y=0.0, energy_used_j=0.0, energy_return_j=0.0, t_decide=t,
            visited=[int(k in visited) for k in range(C)], served=[0.0] * C)
        on1 = tw._on_telemetry(tw.learners[1])
        on1("k", tel(1, 0, 0, 0.0, ()))
        on1("k", tel(1, 2, 4, 3000.0, (1, 3)))  # step 1 (arrival at cluster 1) lost
        assert tw.coordinator.flown(0, 1) == (1, 3)
        tw.coordinator.heading[(0, 1)] = (0, 4000.0, 2)
        assert tw.coordinator.flown(0, 1) == (1, 3, 0) and tw.coordinator.flown(0, 0) == () and tw.coordinator.flown(0, 1, upto=0) == ()
        on0 = tw._on_telemetry(tw.learners[0])  # DBS 0: visits 2, (lost), 4, at steps 1, 2, 3
        on0("k", tel(0, 1, 3, 100.0, (2,)))
        on0("k", tel(0, 3, 5, 900.0, (2, 0, 4)))
        assert tw.coordinator.flown(0, 0) == (2, 0, 4)  # the lost visit in its place, not first
        tw.coordinator.heading[(0, 0)] = (1, 800.0, 2)  # a heading from before its latest telemetry: not believed
        assert tw.coordinator.flown(0, 0) == (2, 0, 4)
        del tw.coordinator.heading[(0, 0)]
        tw.coordinator.seen.pop((0, 0))
        tw.learners[0].pending.clear()
        assert tw.coordinator.planned(0, tw.learners[0], tel(0, 0, 0, 0.0, ())) == -1  # no demonstrations yet
        demos = {0: [[3, 1, 0], [3, 0]], 1: [[5, 2, 0]]}
        from learning.experts import Demo

        from physical.observation import obs_dim

        rng = np.random.default_rng(7)
        for L in tw.learners:  # those its learners imitate (here as if restored with a checkpoint)
            L.trainer.demos.extend(Demo(rng.random((len(a), obs_dim(C)), dtype=np.float32), np.array(a),
                                        np.ones((len(a), C + 1), bool)) for a in demos[L.index])
        tw.learners[1].pending.clear()  # DBS 1's decisions are not asked here
        tw._on_telemetry(tw.learners[0])("k", tel(0, 0, 0, 0.0, ()))
        assert tw.actuator.actuate() == 1 and tw.counters["planned_decisions"] == 1
        view = Batch.stack([tw.mirror.perception.view(0, forecast=tw.mirror.pattern)])
        w = [fit_intent(tw.learners[d].trainer.demos, C) for d in (0, 1)]
        fleet = Fleet.of(view, np.stack(w), [m[0] for m in tw.mirror.members], [m[1] for m in tw.mirror.members])
        plan = solve_best_response(fleet, flown=[(), (1, 3, 0)], done=[False, False]).sequences
        head = tw.coordinator.heading.get((0, 0))
        assert (head[0] if head else -1) == (plan[0][0] if plan[0] else -1)
        # who is done, as DBS 0 decides at 5000 s: DBS 1 on its way to cluster 0, due at 4000 s
        seen, deadlines, instants = [], [], []
        monkeypatch.setattr(tw.planner, "next_hop", lambda view, f, d, w, flown, done, deadline=None, t=None, late=None:
                            seen.append(done) or deadlines.append(deadline) or instants.append(t) or 0)
        at = lambda t: tel(0, 0, 0, t, ())  # noqa: E731
        tw.coordinator.planned(0, tw.learners[0], at(4000.0 + sc.live.actuation_timeout_s - 1.0))
        tw.coordinator.planned(0, tw.learners[0], at(4000.0 + sc.live.actuation_timeout_s + 1.0))
        assert seen == [[False, False], [False, True]]  # its arrival and the wait past, unheard: done
        assert instants == [4000.0 + sc.live.actuation_timeout_s - 1.0, 4000.0 + sc.live.actuation_timeout_s + 1.0]
        # a clock that waits for it (here a manual one) sets no deadline; a realtime one sets it a
        # quarter of the actuation timeout after the DBS began to wait (flight-local: the flight's
        # reports place it on the clock), in wall seconds, and now when that is past
        assert deadlines == [None, None]
        from bridge.clock import RealtimeClock
        from bridge.messages import RequestReport

        from twin.coordinator import PLAN_SHARE

        share = PLAN_SHARE * sc.live.actuation_timeout_s
        monkeypatch.setattr(tw.coordinator, "clock", RealtimeClock(time_scale=60.0, start=5100.0))
        # the deadline is read from the clock during the call: bounded by the times around it
        t0 = time.monotonic()
        tw.coordinator.planned(0, tw.learners[0], at(100.0))  # no report of the flight yet: the share from now
        t1 = time.monotonic()
        assert t0 + share / 60.0 - 0.05 <= deadlines[-1] <= t1 + share / 60.0 + 0.01
        tw._on_report("k", RequestReport(cluster=0, users=[], request_times=[], sizes_bits=[], flight=0, t_local=50.0,
                                         t=5050.0))  # flight 0 launched at 5000 s
        for began, left in ((100.0, share), (100.0 - share / 2, share / 2), (100.0 - 2 * share, 0.0)):
            t0 = time.monotonic()
            tw.coordinator.planned(0, tw.learners[0], at(began))
            t1 = time.monotonic()
            assert t0 + left / 60.0 - 0.05 <= deadlines[-1] <= t1 + left / 60.0 + 0.01, (began, deadlines[-1] - t0)
        # sent home, then on (the home answer never arrived): done, then not
        tw.coordinator.heading.pop((0, 1))
        monkeypatch.setattr(tw.coordinator, "planned", lambda f, L, t: 0 if t.step == 3 else 3)
        for step, node in ((3, 1), (4, 1)):
            on1("k", tel(1, step, node, 1000.0 + step, (1, 3, 0)))
            planned = tw.counters["planned_decisions"]
            tw.actuator.actuate()
            assert tw.counters["planned_decisions"] == planned + 1 and ((0, 1) in tw.coordinator.home) == (step == 3)
    finally:
        tw.close()


def test_twin_takes_one_coordination():
    """``--coordinate`` and ``--no-coordinate`` together are bad input (exit 2, one line naming
    both); ``--coordinate`` takes only the known modes."""
    import subprocess
    import sys
    from pathlib import Path

    exe = str(Path(sys.executable).parent / "twin")
    for extra, says in ((["--coordinate", "planned", "--no-coordinate"], "not allowed with argument"),
                        (["--coordinate", "joint"], "invalid choice: 'joint'")):
        r = subprocess.run([exe, "--scenario", "scenarios/fleet.toml", *extra], cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2 and says in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
