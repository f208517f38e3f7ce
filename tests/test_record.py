"""Recording, inspecting and replaying a live session as MCAP; derived Foxglove channels; the live view.

One short live lockstep run (real ``physical`` and ``twin`` processes through a standalone router on
a free loopback port) is recorded by ``bridge record`` twice over, one of the recorders killed with
SIGKILL mid-run; the twin serves its Foxglove view, read by a websocket client during the run.  The
recording is then replayed into a fresh twin, which must make the live twin's decisions.
"""

from __future__ import annotations

import json
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest

from bridge.messages import Actuation, decode
from bridge.record import RAW_ENCODING, inspect, kind_of_key, read
from tests.live_fixtures import ROOT, Proc, env, free_port, twin, write_scenario
from tests.test_docs_commands import argv, commands

FLEET = "demo"  # scenarios/paper.toml's, which docs/live.md's record command names
BRIDGE = [sys.executable, "-m", "bridge.cli"]
DOC = [c for c in commands(ROOT / "docs" / "live.md") if c.startswith(".venv/bin/bridge ")
       and c.split()[1] in ("record", "inspect", "replay")]


def doc(word: str, **subst: str) -> list[str]:
    """docs/live.md's command line of `bridge WORD ...` (the first; `inspect --json` for 'inspect --json')."""
    lines = [c for c in DOC if c.split()[1] == word.split()[0] and ("--json" in c) == ("--json" in word)]
    assert lines, (word, DOC)
    return argv(lines[0], **subst)


def bridge(*args: str, timeout: float = 60, environ: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*BRIDGE, *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                          env=environ or env())


class ViewClient(threading.Thread):
    """A Foxglove websocket client: takes every advertised channel, subscribes, keeps the first message of each."""

    def __init__(self, port: int, deadline_s: float = 120.0) -> None:
        super().__init__(daemon=True)
        self.port, self.deadline = port, time.monotonic() + deadline_s
        self.channels: dict[int, dict] = {}
        self.first: dict[int, bytes] = {}
        self.n: dict[int, int] = {}
        self.log: list = []
        self.resubscribed = 0
        self.subprotocol = None
        self.error = None
        self.stop = threading.Event()

    def run(self) -> None:
        from websockets.sync.client import connect

        while time.monotonic() < self.deadline and not self.stop.is_set():
            try:
                ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                             open_timeout=2)
                break
            except OSError:
                time.sleep(0.2)
        else:
            self.error = "could not connect"
            return
        with ws:
            self.subprotocol = ws.subprotocol
            subs: dict[int, int] = {}
            when: dict[int, float] = {}
            while time.monotonic() < self.deadline and not self.stop.is_set():
                # a channel subscribed 3 s ago that has sent nothing: subscribe again under a new id
                again = [c for c, t in when.items() if c not in self.first and time.monotonic() - t > 3]
                if again:
                    new = []
                    for c in again:
                        old = [k for k, v in subs.items() if v == c]
                        ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": old}))
                        sub_id = max(subs) + 1
                        subs[sub_id] = c
                        when[c] = time.monotonic()
                        new.append({"id": sub_id, "channelId": c})
                    self.resubscribed += len(new)
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                try:
                    frame = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                except Exception as exc:  # the server went away
                    self.error = repr(exc)
                    return
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    self.log.append(frame[:300])
                    if msg.get("op") == "advertise":
                        new = []
                        for ch in msg["channels"]:
                            self.channels[ch["id"]] = ch
                            sub_id = max(subs, default=0) + 1
                            subs[sub_id] = ch["id"]
                            when[ch["id"]] = time.monotonic()
                            new.append({"id": sub_id, "channelId": ch["id"]})
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                elif frame and frame[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                    sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                    self.first.setdefault(subs.get(sub_id, -1), bytes(frame[13:]))
                    self.n[subs.get(sub_id, -1)] = self.n.get(subs.get(sub_id, -1), 0) + 1


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    sc = write_scenario(tmp, fleet=FLEET)
    (tmp / "scenarios").symlink_to(ROOT / "scenarios")  # the docs' relative paths
    (tmp / "runs").mkdir()
    port, view_port = free_port(), free_port()
    e = env()
    ep = f"tcp/127.0.0.1:{port}"
    router = Proc(["bridge.cli", "router", "--listen", ep], e)
    procs = [router]
    try:
        router.wait_for("listening on", 30)
        rec = subprocess.Popen(doc("record", PORT=str(port)), cwd=tmp, env=e, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)  # docs/live.md's, verbatim
        assert "bridge: recording dronetwin/demo/**" in rec.stdout.readline()
        killed = Proc(["bridge.cli", "record", "--fleet", FLEET, "--out", str(tmp / "killed.mcap"), "--connect", ep,
                       "--flush", "0.2"], e)
        procs += [killed]
        killed.wait_for("bridge: recording", 30)
        tw = twin(sc, tmp / "state", port, e, "--view", str(view_port))
        procs.append(tw)
        tw.wait_for("Foxglove view on", 60)
        client = ViewClient(view_port)
        client.start()
        phys = Proc(["physical.cli", "--scenario", str(sc), "--connect", ep, "--out",
                     str(tmp / "out"), "--flights", "2", "--wait-twin", "60"], e)
        procs.append(phys)
        phys.wait_for("physical: flight   0", 200)
        killed.p.send_signal(signal.SIGKILL)  # mid-run, between flights 0 and 1
        killed.wait(30)
        assert phys.wait(300) == 0, "\n".join(phys.lines[-20:])
        time.sleep(1.0)  # the last payloads reach the recorders and the twin
        stats = bridge("stats", "--json", "--fleet", FLEET, "--connect", ep, "--wait", "1")
        client.stop.set()
        client.join(10)
        tw.stop()
        rec.send_signal(signal.SIGTERM)
        rec_out = rec.communicate(timeout=30)[0]
        assert rec.returncode == 0 and "bridge: recorded " in rec_out, rec_out
        yield {"tmp": tmp, "sc": sc, "file": tmp / "runs" / "session.mcap", "killed": tmp / "killed.mcap", "stats": stats,
               "twin": tw, "rec": rec, "client": client, "flights": tmp / "out" / "flights.jsonl"}
    finally:
        for p in reversed(procs):
            p.stop()


def _counts(path: Path) -> dict[str, int]:
    out: dict[str, int] = {}
    for e in read(str(path)):
        out[e.key] = out.get(e.key, 0) + 1
    return out


def _actuations(path: Path) -> list[tuple]:
    acts = []
    for e in read(str(path)):
        if e.raw and kind_of_key(e.key) == "actuation":
            m = decode(e.data)
            assert isinstance(m, Actuation)
            acts.append((m.flight, m.step, m.next_node, round(m.perception_t, 9), round(m.t, 9)))
    return acts


def test_recorded_counts_match_what_the_processes_report(session):
    assert session["stats"].returncode == 0, session["stats"].stdout + session["stats"].stderr
    rows = {(r["endpoint"], r["link"]): r for r in map(json.loads, session["stats"].stdout.splitlines())}
    c = _counts(session["file"])
    root = f"dronetwin/{FLEET}"
    # the twin stays up after the physical process has gone: its counters of what it received and sent
    back = [r for r in rows.values() if r["endpoint"].startswith("twin") and r["link"] == "backhaul"]
    air = [r for r in rows.values() if r["endpoint"].startswith("twin") and r["link"] == "air"]
    assert back and air, session["stats"].stdout
    back_rx = sum(r["received"] for r in back)
    air_rx = sum(r["received"] for r in air)
    air_tx = sum(r["transmitted"] for r in air)
    assert c[f"{root}/backhaul/wind"] + c[f"{root}/backhaul/requests"] == back_rx > 1000
    assert c[f"{root}/dbs/0/telemetry"] + c[f"{root}/dbs/0/demo"] == air_rx > 12
    assert c[f"{root}/dbs/0/actuation"] == air_tx > 0
    # the twin's own count of what it sent, and the flights' twin decisions
    line = session["twin"].wait_for("twin: stopped;")
    assert f"actuations {c[f'{root}/dbs/0/actuation']};" in line, line
    flights = [json.loads(l) for l in session["flights"].read_text().splitlines()]
    assert sum(f["twin"] for f in flights) <= c[f"{root}/dbs/0/actuation"]
    # bridge inspect reads the same counts, with no decode error
    rep = inspect(str(session["file"]))
    assert rep["complete"] and not rep["damage"] and rep["decode_errors"] == 0
    assert {r["key"]: r["count"] for r in rep["keys"]} == c
    r = subprocess.run(doc("inspect"), cwd=session["tmp"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and f"{root}/dbs/0/actuation" in r.stdout and "file closed" in r.stdout, r.stdout
    rj = subprocess.run(doc("inspect --json"), cwd=session["tmp"], capture_output=True, text=True, timeout=60)
    assert rj.returncode == 0 and json.loads(rj.stdout)["keys"] == rep["keys"]


def test_raw_channels_hold_the_payloads_unchanged_with_a_named_schema(session):
    from mcap.reader import make_reader

    with open(session["file"], "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        raw = {c.topic: c for c in summary.channels.values() if c.message_encoding == RAW_ENCODING}
        assert all(summary.schemas[c.schema_id].name == "dronetwin.v2." + kind_of_key(c.topic) for c in raw.values())
        assert all(summary.schemas[c.schema_id].encoding == "jsonschema" for c in raw.values())
        schema = json.loads(summary.schemas[raw[f"dronetwin/{FLEET}/dbs/0/telemetry"].schema_id].data)
        assert list(schema["properties"])[:5] == ["v", "kind", "seq", "t", "src"]
        for _schema, channel, message in reader.iter_messages(topics=[f"dronetwin/{FLEET}/dbs/0/telemetry"]):
            m = msgpack.unpackb(message.data)
            assert set(m) == set(schema["properties"]) and m["kind"] == "telemetry"
            assert decode(message.data).t == m["t"]  # a payload as signed: it still decodes and checks


def test_a_killed_recorder_leaves_a_readable_file(session):
    full, part = _counts(session["file"]), _counts(session["killed"])
    rep = inspect(str(session["killed"]))
    assert not rep["complete"] and not rep["damage"], rep
    assert rep["messages"] > 100 and rep["decode_errors"] == 0
    raw = {k: n for k, n in part.items() if not k.startswith("/")}
    assert raw and all(n <= full[k] for k, n in raw.items()), (raw, full)
    assert sum(raw.values()) < sum(n for k, n in full.items() if not k.startswith("/"))
    r = bridge("inspect", str(session["killed"]))
    assert r.returncode == 0 and "not closed" in r.stdout, r.stdout + r.stderr


def test_derived_foxglove_channels_read_back_with_the_mcap_reader(session):
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    root = f"/dronetwin/{FLEET}"
    want = {f"{root}/dbs/0/position": "foxglove.LocationFix", f"{root}/dbs/0/track": "foxglove.SceneUpdate",
            f"{root}/clusters": "foxglove.SceneUpdate", f"{root}/dbs/0/actuation": "foxglove.Log",
            f"{root}/links": "dronetwin.LinkCounters"}
    pool = descriptor_pool.DescriptorPool()
    classes = {}
    seen: dict[str, list] = {t: [] for t in want}
    with open(session["file"], "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics=list(want)):
            assert schema.name == want[channel.topic]
            if channel.message_encoding == "protobuf":
                if schema.name not in classes:
                    fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                    for f in fds.file:
                        try:
                            pool.Add(f)
                        except (TypeError, ValueError):  # already added
                            pass
                    classes[schema.name] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                seen[channel.topic].append(classes[schema.name].FromString(message.data))
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                seen[channel.topic].append(json.loads(message.data))
    assert all(seen.values()), {t: len(v) for t, v in seen.items()}
    acts = _actuations(session["file"])
    assert len(seen[f"{root}/dbs/0/actuation"]) == len(acts)
    assert [f"next node {a[2]}" in log.message for a, log in zip(acts, seen[f"{root}/dbs/0/actuation"])] == \
        [True] * len(acts)
    fixes = seen[f"{root}/dbs/0/position"]
    tel = [decode(e.data) for e in read(str(session["file"])) if e.key.endswith("/dbs/0/telemetry")]
    assert len(fixes) == len(tel) and abs(fixes[-1].latitude - tel[-1].y / 111_320.0) < 1e-9
    last_track = seen[f"{root}/dbs/0/track"][-1].entities[0]
    assert len(last_track.lines[0].points) >= 2 and last_track.lines[0].points[-1].x == tel[-1].x
    clusters = seen[f"{root}/clusters"][-1].entities
    assert len(clusters) >= 2 and all("pending" in e.texts[0].text for e in clusters)
    links = seen[f"{root}/links"]
    ticks = [l for l in links if l["source"] == "clock_tick"]
    assert ticks and ticks[-1]["transmitted"]["air/up"] >= ticks[0]["transmitted"]["air/up"]


def test_the_twin_serves_the_derived_channels_on_a_foxglove_websocket(session):
    client = session["client"]
    assert client.error is None, client.error
    topics = {ch["topic"]: cid for cid, ch in client.channels.items()}
    root = f"/dronetwin/{FLEET}"
    for t in (f"{root}/dbs/0/position", f"{root}/dbs/0/track", f"{root}/clusters", f"{root}/dbs/0/actuation",
              f"{root}/links"):
        assert t in topics, sorted(topics)
        assert topics[t] in client.first, (t, client.n, topics, client.log)
    assert client.channels[topics[f"{root}/dbs/0/position"]]["schemaName"] == "foxglove.LocationFix"
    links = json.loads(client.first[topics[f"{root}/links"]])
    assert links["source"] in ("clock_tick", "clock_ack", "link_stats")


def test_a_twin_replayed_against_the_recording_makes_the_same_decisions(session, tmp_path):
    live = _actuations(session["file"])
    assert len(live) >= 3
    port = free_port()
    e = env()
    out = tmp_path / "replayed.mcap"
    rep = subprocess.Popen(doc("replay", REPLAY_PORT=str(port)), cwd=session["tmp"], env=e,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # docs/live.md's, verbatim
    tw = None
    try:
        time.sleep(0.5)
        tw = twin(session["sc"], tmp_path / "state", port, e, "--record", str(out))
        so, se = rep.communicate(timeout=240)
        assert rep.returncode == 0, so + se
        assert "lockstep steps acknowledged" in so, so
        time.sleep(0.5)
    finally:
        if rep.poll() is None:
            rep.kill()
        if tw is not None:
            tw.stop()
    replayed = _actuations(out)
    assert replayed == live, (replayed, live)


def test_replay_timed_publishes_every_payload(session, tmp_path):
    port = free_port()
    e = env()
    sink = Proc(["bridge.cli", "record", "--fleet", FLEET, "--out", str(tmp_path / "copy.mcap"), "--listen",
                 f"tcp/127.0.0.1:{port}", "--mode", "peer", "--raw-only"], e)
    try:
        sink.wait_for("bridge: recording", 30)
        time.sleep(0.5)
        r = bridge("replay", str(session["killed"]), "--speed", "50", "--connect", f"tcp/127.0.0.1:{port}",
                   "--mode", "peer", environ=e, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "not closed by its recorder" in r.stdout
        time.sleep(1.0)
    finally:
        sink.stop()
    orig = {k: n for k, n in _counts(session["killed"]).items() if not k.startswith("/")}
    assert _counts(tmp_path / "copy.mcap") == orig


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    cases = [(["inspect", str(tmp_path / "missing.mcap")], "missing.mcap: no such file"),
             (["inspect", str(junk)], "junk.mcap: not an MCAP file"),
             (["replay", str(junk), "--lockstep"], "junk.mcap: not an MCAP file"),
             (["replay", str(tmp_path / "missing.mcap")], "missing.mcap: no such file"),
             (["record", "--out", str(tmp_path / "r.mcap"), "dronetwin/**/a**b"], "not a zenoh key expression"),
             (["record", "--out", str(tmp_path / "no" / "r.mcap")], "no such directory"),
             (["replay", str(junk), "--speed", "0"], "must be > 0")]
    for args, text in cases:
        r = bridge(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and text in lines[0], (args, r.stderr)
    for prog in ("twin", "physical"):
        r = subprocess.run([sys.executable, "-m", f"{prog}.cli", "--scenario", str(ROOT / "scenarios" / "paper.toml"),
                            "--record", str(tmp_path / "no" / "x.mcap")], cwd=ROOT, capture_output=True, text=True,
                           timeout=60, env=env())
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--record" in r.stderr, r.stderr
    for cmd in (["record", "--help"], ["inspect", "--help"], ["replay", "--help"]):
        r = bridge(*cmd)
        assert r.returncode == 0 and "usage: bridge " + cmd[0] in r.stdout


def test_derived_channels_draw_each_link_s_messages_however_the_sender_numbers_them():
    """A process numbers each link's messages on its own: a telemetry numbered below the same
    sender's last clock tick is still drawn (a receiver's replay window per source would refuse it)."""
    from bridge.auth import KeyRing
    from bridge.derive import Deriver
    from bridge.messages import ClockTick, Telemetry, encode

    ring = KeyRing.from_secret(b"derive-test-secret-0123456789abcdef")
    out = []
    dv = Deriver("f", keyring=ring)
    dv.add_sink(lambda topic, schema, enc, data, t_ns: out.append(topic))
    sign = ring.signer("physical")
    dv.feed("dronetwin/f/clock/tick", encode(ClockTick(n=1, sent={}, seq=10**9, src="physical"), sign), 1)
    for i in (1, 2):
        tel = Telemetry(dbs=0, flight=0, step=i, node=1, x=10.0 * i, y=0.0, energy_used_j=1.0, energy_return_j=2.0,
                        seq=i, src="physical")
        dv.feed("dronetwin/f/dbs/0/telemetry", encode(tel, sign), 2)
    assert out.count("/dronetwin/f/dbs/0/position") == 2 and dv.refused == 0, (out, dv.refused)


@pytest.mark.parametrize("keys_given", [True, False])
def test_record_derives_channels_only_from_what_the_run_s_keys_authenticate(tmp_path, keys_given):
    """A genuine telemetry, a forged one (signed with another run's physical key) and one signed
    with the run's operator key reach `bridge record`: all are recorded raw, only the genuine one
    is drawn; without the run's keys nothing is."""
    from bridge_fixtures import wait_routed

    from bridge import keys as K
    from bridge.auth import KeyRing, new_keys
    from bridge.messages import Telemetry, encode
    from bridge.transport import ZenohTransport, zenoh_config

    own, other = new_keys(tmp_path / "keys"), new_keys(tmp_path / "other")
    environ = {k: v for k, v in env().items() if k not in ("DRONETWIN_KEY", "DRONETWIN_KEYS")}
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "r.mcap"
    rec = Proc(["bridge.cli", "record", "--fleet", "auth", "--out", str(out), "--listen", ep, "--mode", "peer",
                *(["--keys", str(own)] if keys_given else [])], {**environ, "PYTHONPATH": str(ROOT)},
               cwd=tmp_path)  # not the repository: no demo keys in runs/live/keys
    key = K.telemetry("auth", 0)
    try:
        line = rec.wait_for("bridge: recording", 30)
        assert ("derived channels from what the keys of" in line) == keys_given, line
        assert keys_given or "raw channels only" in line and "no keys were found" in line, line
        with ZenohTransport(zenoh_config(connect=[ep]), name="pub") as tr:
            wait_routed(tr, key)
            # the run's physical key; another run's; the run's operator key, which vouches for no telemetry
            for i, (ring, kid) in enumerate(((KeyRing.from_dir(own), "physical"), (KeyRing.from_dir(other), "physical"),
                                             (KeyRing.from_dir(own), "operator"))):
                m = Telemetry(dbs=0, flight=0, step=i, node=1, x=100.0 * (i + 1), y=0.0, energy_used_j=1.0,
                              energy_return_j=2.0, seq=i + 1, src=kid)
                tr.publish(key, encode(m, ring.signer(kid)))
            time.sleep(1.0)
        rec.p.send_signal(signal.SIGTERM)
        assert rec.wait(30) == 0
    finally:
        rec.stop()
    assert _counts(out).get(key) == 3  # all recorded raw
    fixes = [e for e in read(str(out)) if e.key == "/dronetwin/auth/dbs/0/position"]
    assert len(fixes) == (1 if keys_given else 0)
    last = rec.wait_for("bridge: recorded")
    assert ("2 payloads not derived" in last) == keys_given, last


def test_a_damaged_recording_stops_inspect_and_replay_at_the_damage(session, tmp_path):
    from mcap.reader import make_reader

    with open(session["file"], "rb") as fh:  # zeroes over the middle of the chunk in the middle
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) >= 2, len(chunks)
    c = chunks[len(chunks) // 2]
    data = bytearray(session["file"].read_bytes())
    mid = c.chunk_start_offset + c.chunk_length // 2
    data[mid:mid + 64] = bytes(64)
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(bytes(data))
    rep = inspect(str(bad))
    assert rep["damage"] and 0 < rep["messages"] < inspect(str(session["file"]))["messages"], rep["damage"]
    r = bridge("inspect", str(bad))
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "damaged" in r.stderr, r.stderr
    port = free_port()
    r = bridge("replay", str(bad), "dronetwin/demo/hello/*", "--speed", "1000", "--listen", f"tcp/127.0.0.1:{port}",
               timeout=120)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "damaged, replay stopped there" in r.stderr, r.stderr
