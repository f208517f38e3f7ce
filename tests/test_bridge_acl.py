"""The example router config (usrpwd + deny-by-default ACL) on loopback, in-process."""

import json
import threading
from pathlib import Path

import pytest
import zenoh

from bridge import keys
from bridge.errors import TransportError
from bridge.transport import ZenohTransport, zenoh_config

from bridge_fixtures import free_port, wait_for

HERE = Path(__file__).resolve().parent.parent / "scenarios" / "zenoh"
FLEET = "acl"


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


def test_only_the_twin_may_put_on_actuation_keys():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _router(endpoint)
    try:
        with _client("twin", endpoint) as twin, _client("physical", endpoint) as dbs, \
                _client("operator", endpoint) as operator, _client("physical", endpoint) as forger:
            at_dbs, at_twin = [], []
            cond = threading.Condition()

            def collect(box):
                def cb(key, payload):
                    with cond:
                        box.append((key, payload))
                        cond.notify_all()
                return cb

            dbs.subscribe(keys.all_keys(FLEET), collect(at_dbs))
            twin.subscribe(keys.all_keys(FLEET), collect(at_twin))
            act = keys.actuation(FLEET, 0)
            # the twin's actuations reach the DBS (republish until the subscription is routed)
            assert wait_for(lambda: (twin.publish(act, b"from-twin"), bool(at_dbs))[1], timeout=10, poll=0.05)
            # any other identity's actuation is dropped by the router, while its allowed puts pass;
            # each forger's puts come in order from one session, so once the allowed put arrived,
            # the forged actuation before it had its chance
            for who, allowed_key in ((operator, keys.link_control(FLEET, "air")),
                                     (forger, keys.telemetry(FLEET, 0))):
                marker = f"allowed-from-{who.name}-{id(who)}".encode()
                who.publish(act, b"forged")
                with cond:
                    assert cond.wait_for(lambda: (who.publish(allowed_key, marker),
                                                  any(p == marker for _, p in at_dbs))[1], timeout=10)
            assert {p for k, p in at_dbs if k == act} == {b"from-twin"}, at_dbs
            assert b"forged" not in {p for _, p in at_twin}
            assert any(p == b"from-twin" for _, p in at_dbs)
        # a wrong password cannot even connect
        with pytest.raises(TransportError):
            _client("twin", endpoint, password="wrong-password")
    finally:
        router.close()
