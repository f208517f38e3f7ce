"""The twin in-process: intent privacy, the demonstrations store, the mirror's prediction."""

from __future__ import annotations

import dataclasses
import os
import secrets

import numpy as np
import pytest
import torch

from bridge import keys
from bridge.clock import ManualClock
from bridge.messages import Demonstration, RequestReport, Stamper, Telemetry, WindReport, decode
from bridge.transport import MemoryBus, MemoryTransport
from learning.gail import GAILConfig
from physical.dbs import expert_flight
from physical.observation import obs_dim
from physical.scenario import load
from physical.world import make_world
from tests.live_fixtures import write_scenario
from twin.store import DemoStore

KEY = "hex:" + secrets.token_hex(32)


@pytest.fixture(autouse=True)
def _key(monkeypatch):
    monkeypatch.setenv("DRONETWIN_KEY", KEY)


def _small_cfg():
    cfg = GAILConfig()
    return dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, steps_per_epoch=200, train_worlds=32))


def _feed(sc_phys, tr, clock, n_demos):
    """Sensor reports, a telemetry and demonstrations as the physical side would publish them."""
    stamp = Stamper("physical", clock)
    w = make_world(sc_phys, 123)
    xy = w.wind.station_xy()
    for s in range(len(xy)):
        u, v = w.wind.at(xy[s], -60.0)
        tr.publish(keys.backhaul("test", "wind"), _enc(stamp(WindReport(s, *xy[s], u, v, flight=0, t_local=-60.0))))
    idx = np.flatnonzero(w.announce_t <= -60.0)
    for c in np.unique(w.user_cluster[idx]):
        ii = idx[w.user_cluster[idx] == c]
        tr.publish(keys.backhaul("test", "requests"), _enc(stamp(RequestReport(
            cluster=int(c), users=ii.tolist(), request_times=w.request_t[ii].tolist(),
            sizes_bits=w.request_bits[ii].tolist(), flight=0, t_local=-60.0))))
    tel = Telemetry(dbs=0, flight=0, step=0, node=0, x=0.0, y=0.0, energy_used_j=0.0, energy_return_j=0.0,
                    t_decide=0.0, visited=[0] * 5, served=[0.0] * 5)
    tr.publish(keys.telemetry("test", 0), _enc(stamp(tel)))
    for i in range(n_demos):
        ex = expert_flight(make_world(sc_phys, 500 + i), np.asarray(sc_phys.intent.weights))
        tr.publish(keys.demo("test", 0), _enc(stamp(Demonstration(
            dbs=0, flight=-1 - i, world_seed=500 + i, nodes=ex.actions,
            observations=[list(map(float, o)) for o in ex.observations], actions=ex.actions,
            masks=[[int(m) for m in row] for row in ex.masks], times=ex.times, energies=ex.energies,
            served=ex.served))))


def _enc(msg):
    """As the physical process sends it: signed with the physical role's key."""
    from bridge.auth import KeyRing
    from bridge.messages import encode

    return encode(msg, KeyRing.from_secret(bytes.fromhex(KEY[4:])).signer("physical"))


def _twin_run(tmp_path, name, intent_line, demos_from):
    from twin.process import TwinProcess

    sc_file = write_scenario(tmp_path, fleet="test", name=f"{name}.toml",
                             extra=f"\n[physical.intent]\n{intent_line}\n")
    sc_twin = load(sc_file, role="twin")
    assert sc_twin.intent is None
    bus = MemoryBus()
    clock = ManualClock()
    twin_tr, phys_tr = MemoryTransport(bus), MemoryTransport(bus)
    out = []
    phys_tr.subscribe(keys.actuation("test", "*"), lambda k, p: out.append(p))
    torch.manual_seed(0)
    tw = TwinProcess(sc_twin, twin_tr, clock, tmp_path / name, lockstep=False, config=_small_cfg(), seed=0,
                     min_demos=2, echo=lambda s: None, seq_start=1)
    try:
        clock.set(1.0)
        before = [p.detach().clone() for p in tw.trainer.model.parameters()]
        _feed(demos_from, phys_tr, clock, n_demos=0)
        tw.actuator.actuate()
        clock.advance(10.0)
        silent = list(out)  # no demonstration yet: no policy, nothing published
        _feed(demos_from, phys_tr, clock, n_demos=3)
        assert tw.intake.encode(clock.now(), force=True) == 3  # encoded in the twin's own view
        tw.schedule.train(2)
        tw.actuator.actuate()
        clock.advance(10.0)  # the air link's delay: deliver what is due
        params = [p.detach().clone() for p in tw.trainer.model.parameters()]
        return before, silent, list(out), params, (tmp_path / name / "metrics.csv").read_text()
    finally:
        tw.close()


def test_twin_output_identical_when_only_the_intent_differs(tmp_path):
    phys = load(write_scenario(tmp_path, fleet="test", name="demos.toml"))  # one DBS publishes the demos
    a = _twin_run(tmp_path, "a", "weights = [1.0, 0.2, 0.7, 0.1, 0.5]", phys)
    b = _twin_run(tmp_path, "b", "weights = [0.1, 0.9, 0.3, 1.0, 0.2]", phys)
    assert a[1] == [] and b[1] == []  # nothing before the first demonstration
    for pa, pb in zip(a[0], b[0]):
        assert torch.equal(pa, pb)
    assert a[2] == b[2] and len(a[2]) == 1  # the same actuation bytes
    for pa, pb in zip(a[3], b[3]):
        assert torch.equal(pa, pb)
    strip_wall = lambda text: [line.rsplit(",", 1)[0] for line in text.splitlines()]  # noqa: E731
    assert strip_wall(a[4]) == strip_wall(b[4])  # same metrics (but for the wall time column)


def test_demo_store_survives_a_torn_write_and_dedupes(tmp_path):
    p = tmp_path / "demos.bin"
    s = DemoStore(p)
    assert s.append({"dbs": 0, "flight": 1, "world_seed": 7, "obs": [[0.5]], "actions": [0], "masks": [[1]]})
    assert not s.append({"dbs": 0, "flight": 1, "world_seed": 7, "obs": [[0.5]], "actions": [0], "masks": [[1]]})
    assert s.append({"dbs": 0, "flight": 2, "world_seed": 8, "obs": [[0.25]], "actions": [0], "masks": [[1]]})
    s.close()
    with open(p, "ab") as fh:  # a crash in the middle of the next record
        fh.write(b"\x00\x00\x01\x00partial")
    s2 = DemoStore(p)
    assert [r["flight"] for r in s2.records] == [1, 2]
    assert s2.append({"dbs": 0, "flight": 3, "world_seed": 9, "obs": [[1.0]], "actions": [0], "masks": [[1]]})
    s2.close()
    assert [r["flight"] for r in DemoStore(p).records] == [1, 2, 3]


def _rec(i, width=4):
    return {"dbs": 0, "flight": i, "world_seed": 100 + i, "obs": [[0.1 * i] * width] * 3, "actions": [1, 2, 0],
            "masks": [[1] * 6] * 3}


def test_demo_store_keeps_every_intact_record_past_a_damaged_one(tmp_path):
    """One flipped byte in the middle of demos.bin (or garbage inside it) costs that record only:
    the store resynchronises past it, keeps the 299 others, moves the damaged bytes aside (never
    deleted, with their offsets) and says so in one line; a record of the wrong width is damage
    too."""
    import json

    p = tmp_path / "demos.bin"
    s = DemoStore(p)
    for i in range(300):
        assert s.append(_rec(i))
        if i == 74:
            at = p.stat().st_size  # a boundary between two records
    s.close()
    data = bytearray(p.read_bytes())
    size = len(data)
    data[size // 2] ^= 0x40  # one flipped byte in the middle
    data[at:at] = b"\xff" * 8192  # and a stretch of garbage between two records further up
    p.write_bytes(bytes(data))
    lines = []
    s2 = DemoStore(p, check=lambda r: all(len(o) == 4 for o in r["obs"]), warn=lines.append)
    kept = [r["flight"] for r in s2.records]
    assert len(kept) == 299 and len(set(kept)) == 299 and set(range(300)) - set(kept) != set()
    assert len(lines) == 1 and "2 damaged stretch(es)" in lines[0] and "299 intact records kept" in lines[0]
    aside = next(tmp_path.glob("demos.bin.damaged-*[0-9]"))
    index = json.loads(aside.with_name(aside.name + ".json").read_text())
    assert sum(b - a for a, b in index["spans"]) == aside.stat().st_size > 8192  # every damaged byte kept
    assert s2.append(_rec(1000))
    s2.close()
    again = []
    s3 = DemoStore(p, warn=again.append)  # the repaired file is clean now
    assert not again and [r["flight"] for r in s3.records] == kept + [1000]
    s3.close()
    s4 = DemoStore(p, check=lambda r: all(len(o) == 5 for o in r["obs"]), warn=again.append)  # other width
    assert s4.records == [] and len(again) == 1 and "0 intact records kept" in again[0]
    s4.close()


def test_demo_store_converts_the_earlier_format_keeping_the_original(tmp_path):
    import struct

    import msgpack

    p = tmp_path / "demos.bin"
    with open(p, "wb") as fh:  # the format before per-record checksums
        for i in range(3):
            body = msgpack.packb(_rec(i), use_bin_type=True)
            fh.write(struct.pack(">I", len(body)) + body)
    original = p.read_bytes()
    lines = []
    s = DemoStore(p, warn=lines.append)
    assert [r["flight"] for r in s.records] == [0, 1, 2] and "converted" in lines[0]
    assert (tmp_path / "demos.bin.v1").read_bytes() == original
    s.close()
    assert [r["flight"] for r in DemoStore(p).records] == [0, 1, 2]


def test_mirror_predicts_state_at_decision_time(tmp_path):
    from twin.mirror import Mirror

    sc = load(write_scenario(tmp_path, fleet="test"), role="twin")
    m = Mirror(sc)
    tel = Telemetry(dbs=0, flight=3, step=2, node=4, x=0.0, y=0.0, energy_used_j=1.5e5, energy_return_j=0.0,
                    t_decide=1234.0, visited=[0, 0, 0, 1, 0], served=[0, 0, 0, 4.0, 0])
    st = m.predicted_state(tel)
    assert st.t[0] == 1234.0 and st.e[0] == 1.5e5 and st.node[0] == 4 and st.visited[0, 3] and st.served[0, 3] == 4
    m.on_wind(WindReport(0, 2500.0, 2500.0, 8.0, 0.0, flight=3, t_local=1000.0))
    m.on_wind(WindReport(0, 2500.0, 2500.0, 2.0, 0.0, flight=3, t_local=1100.0))
    v = m.perception.view(3)
    # the mirror holds the last report (persistence), as the views it is trained on do
    later = 1100.0 + 3 * sc.wind.ou_tau_s
    assert v.wind.at([2500.0, 2500.0], 1100.0)[0] == pytest.approx(2.0) == v.wind.at([2500.0, 2500.0], later)[0]
    # as it was at t = 1050: only the first report
    assert m.perception.view(3, at=1050.0).wind.at([2500.0, 2500.0], 1100.0)[0] == pytest.approx(8.0)
    # an Ornstein-Uhlenbeck forecast relaxes from the last report (2 m/s) toward the running mean (5 m/s)
    from physical.perception import Reports

    ou = Reports(sc, predict_wind=True)
    for w in (8.0, 2.0):
        ou.add_wind(3, 0, 1000.0 if w == 8.0 else 1100.0, w, 0.0)
    vo = ou.view(3)
    assert vo.wind.at([2500.0, 2500.0], 1100.0)[0] == pytest.approx(2.0, abs=0.3)
    assert vo.wind.at([2500.0, 2500.0], later)[0] == pytest.approx(5.0, abs=0.3)
    obs, mask, pt = m.decision_input(tel)
    assert obs.shape == (1, obs_dim(5)) and mask.shape == (1, 6) and not mask[0, 4] and pt == 1100.0


def test_the_learned_pattern_survives_a_restart(tmp_path):
    """What the predictor learned is in the twin's checkpoint (pattern.json): a twin restarted
    on the same state directory forecasts with the same pattern and trains in the worlds of it
    at once, before any new flight; a damaged pattern file is reported, not raised."""
    from twin.offline import flight_log
    from twin.process import TwinProcess

    sc_file = write_scenario(tmp_path, fleet="test", extra='\n[users]\npeak_pattern = "recurring"\n')
    sc_phys, sc_twin = load(sc_file), load(sc_file, role="twin")

    def start():
        said = []
        tw = TwinProcess(sc_twin, MemoryTransport(MemoryBus()), ManualClock(), tmp_path / "state", lockstep=False,
                         config=_small_cfg(), seed=0, min_demos=1, echo=said.append)
        return tw, said

    tw, _ = start()
    try:
        for s in range(6):
            tw.mirror.learner.add_flight(flight_log(make_world(sc_phys, 900 + s), sc_twin.live.report_interval_s,
                                                    sc_twin.wind.history_s))
        tw.intake.update_world()
        learned = tw.mirror.pattern
        assert learned is not None and tw.trainer.env.pool.perception.forecast == "world"
        tw.checkpoint()
    finally:
        tw.close()
    again, _ = start()
    try:
        assert len(again.mirror.learner) == 6
        for a, b in zip(dataclasses.astuple(again.mirror.pattern), dataclasses.astuple(learned)):
            assert np.array_equal(np.asarray(a), np.asarray(b))
        assert again.trainer.env.pool.perception.forecast == "world"  # the learned worlds, not the scenario's
    finally:
        again.close()
    (tmp_path / "state" / "ckpt" / "pattern.json").write_text('{"clusters": 5, "flights": [[1]]}')
    damaged, said = start()
    try:
        assert damaged.mirror.pattern is None and any("not restored" in s for s in said)
    finally:
        damaged.close()


def test_the_planning_twin_sends_the_exact_plan_on_its_view_with_the_intent_it_inferred(tmp_path, monkeypatch):
    """``twin --policy planned`` with one DBS: no plan before a demonstration (its learner's policy
    decides); then the actuation is the next hop of the exact plan (:func:`physical.planner.solve`)
    on the mirror's view of the flight, from the DBS's predicted state, with the weights inferred
    from the demonstrations its learner imitates (``twin.fleet.fit_intent``), never the intent;
    ``policy="gail"`` never plans; an unknown policy is refused."""
    import dataclasses

    from bridge.clock import ManualClock
    from bridge.messages import RequestReport, Telemetry
    from bridge.transport import MemoryBus, MemoryTransport
    from learning.experts import expert_demos
    from learning.gail import GAILConfig
    from physical.core import HOME
    from physical.planner import solve
    from physical.scenario import load
    from twin.fleet import fit_intent
    from twin.process import TwinProcess

    monkeypatch.setenv("DRONETWIN_KEY", "hex:" + "ab" * 32)
    from tests.live_fixtures import ROOT

    path = ROOT / "scenarios" / "paper.toml"
    sc = load(path, role="twin")
    cfg = GAILConfig()
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, steps_per_epoch=200, train_worlds=16))
    with pytest.raises(ValueError, match="policy: 'bogus'"):
        TwinProcess(sc, MemoryTransport(MemoryBus()), ManualClock(), tmp_path / "x", config=cfg,
                    echo=lambda s: None, policy="bogus")
    C = sc.clusters.count
    tel = Telemetry(dbs=0, flight=0, step=0, node=0, x=0.0, y=0.0, energy_used_j=0.0, energy_return_j=0.0,
                    t_decide=0.0, visited=[0] * C, served=[0.0] * C)
    demos = expert_demos(load(path), n=12)
    for policy in ("planned", "gail"):
        tw = TwinProcess(sc, MemoryTransport(MemoryBus()), ManualClock(), tmp_path / policy, lockstep=False,
                         config=cfg, echo=lambda s: None, policy=policy, min_epochs=0)
        try:
            for k in range(C):  # requests at every cluster, at times a DBS can reach
                tw.mirror.on_requests(RequestReport(cluster=k, users=[10 * k + j for j in range(4)],
                                                    request_times=[600.0 + 400.0 * k + 30.0 * j for j in range(4)],
                                                    sizes_bits=[1e6] * 4, flight=0, t_local=0.0))
            assert tw.coordinator.planned(0, tw.learners[0], tel) == -1 or policy == "gail"  # no demonstration yet
            tw.learners[0].trainer.add_demonstrations(demos)
            tw._on_telemetry(tw.learners[0])("k", tel)
            sent = []
            tw.learners[0].down.send = lambda key, msg: sent.append(msg)
            assert tw.actuator.actuate() == 1
            if policy == "gail":
                assert tw.counters["planned_decisions"] == 0 and tw.counters["policy_decisions"] == 1
                continue
            w = fit_intent(tw.learners[0].trainer.training_demos(), C)
            plan = solve(tw.mirror.view(0), w, start=tw.mirror.predicted_state(tel))
            assert sent[0].next_node == (plan.sequence[0] + 1 if plan.sequence else HOME) != HOME
            assert tw.counters["planned_decisions"] == 1 and tw.counters["policy_decisions"] == 0
        finally:
            tw.close()
