"""The example router config (usrpwd + deny-by-default ACL, scenarios/zenoh/) on loopback: each
identity may put only its role's keys and hold only its own liveliness token, and a whole run
goes through it (clock, presence, fault control)."""

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from bridge import keys
from bridge.errors import TransportError
from bridge.transport import ZenohTransport, zenoh_config

from bridge_fixtures import free_port, wait_for

ROOT = Path(__file__).resolve().parent.parent
HERE = ROOT / "scenarios" / "zenoh"
FLEET = "acl"
DICT = f'transport/auth/usrpwd/dictionary_file:{json.dumps(str(HERE / "credentials.example.txt"))}'


def _router(endpoint):
    conf = zenoh.Config.from_file(str(HERE / "router-acl.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(str(HERE / "credentials.example.txt")))
    return zenoh.open(conf)


def _client(name, endpoint, password=None):
    conf = zenoh_config(connect=[endpoint], mode="client", file=str(HERE / f"{name}-client.json5"),
                        overrides={"connect/timeout_ms": 3000, "connect/exit_on_failure": True,
                                   **({"transport/auth/usrpwd/password": password} if password else {})})
    return ZenohTransport(conf, name=name)


# what each identity may put (and so, by the deny-by-default rule, nothing else)
MAY_PUT = {
    "twin": [keys.actuation(FLEET, 0), keys.clock(FLEET, "ack"), keys.hello(FLEET, "twin"),
             keys.link_ack(FLEET, "air"), keys.link_stats(FLEET, "air")],
    "physical": [keys.telemetry(FLEET, 0), keys.demo(FLEET, 0), keys.sensing(FLEET, "wind"),
                 keys.backhaul(FLEET, "requests"), keys.clock(FLEET, "tick"), keys.hello(FLEET, "physical"),
                 keys.link_ack(FLEET, "air"), keys.link_stats(FLEET, "air")],
    "operator": [keys.link_control(FLEET, "air")],
}
EVERY = sorted({k for ks in MAY_PUT.values() for k in ks})


def test_each_identity_may_put_only_its_roles_keys():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(endpoint)
    try:
        with _client("physical", endpoint) as observer:  # any identity may receive everything
            got: list[tuple[str, bytes]] = []
            cond = threading.Condition()

            def on(key, payload):
                with cond:
                    got.append((key, payload))
                    cond.notify_all()

            observer.subscribe(keys.all_keys(FLEET), on)
            for who, allowed in MAY_PUT.items():
                with _client(who, endpoint) as c:
                    # a put of the identity's own that arrives proves the route is up (republish until it does)
                    marker = f"route-{who}".encode()
                    assert wait_for(lambda: (c.publish(allowed[0], marker), any(p == marker for _, p in got))[1],
                                    timeout=10, poll=0.05), who
                    for key in EVERY:
                        c.publish(key, f"{who}>{key}".encode())
                    last = f"last-{who}".encode()
                    with cond:  # the session's puts arrive in order: once the last is in, the others had their chance
                        assert cond.wait_for(lambda: (c.publish(allowed[0], last),
                                                      any(p == last for _, p in got))[1], timeout=10)
            arrived = {p.decode() for _, p in got if b">" in p}
            expected = {f"{who}>{key}" for who, ks in MAY_PUT.items() for key in ks}
            assert arrived == expected, (sorted(arrived - expected), sorted(expected - arrived))
        with pytest.raises(TransportError):  # a wrong password cannot even connect
            _client("twin", endpoint, password="wrong-password")
    finally:
        router.close()


def test_only_the_twin_may_hold_the_twins_liveliness_token():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(endpoint)
    try:
        with _client("physical", endpoint) as physical, _client("operator", endpoint) as operator:
            seen = []
            physical.session.liveliness().declare_subscriber(keys.liveliness(FLEET, "*"),
                                                             lambda s: seen.append(str(s.key_expr)), history=True)
            operator.declare_token(keys.liveliness(FLEET, "twin"))  # an impostor
            time.sleep(1.0)
            assert seen == []
            with _client("twin", endpoint) as twin:
                twin.declare_token(keys.liveliness(FLEET, "twin"))
                assert wait_for(lambda: keys.liveliness(FLEET, "twin") in seen, timeout=10)
    finally:
        router.close()


def test_a_run_through_the_acl_router(tmp_path):
    """The documented deployment: a standalone router with the ACL, the physical process and the
    twin as its clients under their identities, an operator partitioning the air link.  The run
    goes on (clock ticks and acks, hellos and demonstrations all pass) and the DBS follows the
    twin."""
    from tests.live_fixtures import Proc, env, flights, write_scenario

    tmp = tmp_path
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    sc = write_scenario(tmp, fleet=FLEET)
    e = env()
    router = Proc(["bridge.cli", "router", "--zenoh-config", str(HERE / "router-acl.json5"), "--listen", ep, "--cfg",
                   DICT], e)
    tw = ph = None
    try:
        router.wait_for("listening on", timeout=30)
        common = ["--scenario", str(sc), "--connect", ep]
        tw = Proc(["twin.cli", *common, "--zenoh-config", str(HERE / "twin-client.json5"), "--state", str(tmp / "twin"),
                   "--steps-per-epoch", "300", "--train-worlds", "64", "--warmup-epochs", "4", "--min-demos", "4",
                   "--train-every", "1800"], e)
        ph = Proc(["physical.cli", *common, "--zenoh-config", str(HERE / "physical-client.json5"), "--out",
                   str(tmp / "phys"), "--flights", "3", "--wait-twin", "60"], e)
        ph.wait_for("twin appeared", timeout=120)
        ph.wait_for("flight   0 ", timeout=300)
        r = subprocess.run([sys.executable, "-m", "bridge.cli", "fault", "show", "air", "--scenario", str(sc),
                            "--connect", ep, "--zenoh-config", str(HERE / "operator-client.json5"), "--wait", "2"],
                           cwd=ROOT, env=e, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and r.stdout.count(" ok ") == 4, r.stdout + r.stderr
        assert ph.wait(400) == 0, "\n".join(ph.lines[-20:])
    finally:
        for p in (ph, tw, router):
            if p is not None:
                p.stop()
    fl = flights(tmp / "phys")
    assert len(fl) == 3 and sum(f["twin"] for f in fl) > 0, [(f["twin"], f["onboard"]) for f in fl]
