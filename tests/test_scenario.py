"""Scenario schema, role-aware loading and the CLI's exit code 2 on bad input."""

import subprocess
import sys

import numpy as np
import pytest

from physical import scenario
from tests.model_fixtures import PAPER, ROOT, paper

GOOD = PAPER.read_text()


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_paper_scenario_has_table_one():
    sc = paper()
    assert (sc.radio.altitude_m, sc.dbs.ground_speed_mps, sc.dbs.battery_wh) == (50.0, 20.0, 100.0)
    assert (sc.users.request_bits, sc.radio.bandwidth_hz, sc.radio.carrier_hz) == (10e6, 1e6, 2e9)
    assert (sc.radio.tx_power_dbm, sc.radio.noise_psd_dbm_hz) == (23.0, -174.0)
    assert (sc.users.count, sc.clusters.count, sc.area.size_m) == (52, 5, 20_000.0)


def test_twin_role_cannot_see_the_intent():
    sc = paper(role="twin")
    assert sc.intent is None
    assert "physical" not in sc.sections
    with pytest.raises(scenario.ScenarioError):
        sc.with_intent([1, 1, 1, 1, 1])


@pytest.mark.parametrize("edit, key", [
    (("[clusters]\ncount = 5", "[clusters]\ncuont = 5\ncount = 5"), "clusters.cuont"),
    (("altitude_m = 50.0", 'altitude_m = "high"'), "radio.altitude_m"),
    (("battery_wh = 100.0", "battery_wh = -3.0"), "dbs.battery_wh"),
    (("weights = [1.0, 0.2, 0.7, 0.1, 0.5]", "weights = [1.0, 0.2]"), "physical.intent.weights"),
    (("[links.air]\ndelay = 1.0", "[links.air]\ndealy = 1.0"), "links.air.dealy"),
])
def test_bad_values_name_the_key(tmp_path, edit, key):
    old, new = edit
    assert old in GOOD
    p = _write(tmp_path, GOOD.replace(old, new))
    with pytest.raises(scenario.ScenarioError) as ei:
        scenario.load(p)
    assert key in str(ei.value) and str(p) in str(ei.value)


def test_unknown_key_suggests():
    p_text = GOOD.replace("[clusters]\ncount = 5", "[clusters]\ncuont = 5\ncount = 5")
    with pytest.raises(scenario.ScenarioError, match="did you mean 'count'"):
        scenario.parse(p_text, "x.toml")


def test_sensing_delay_has_one_home():
    # the onboard perception's age is the `sensing` link's delay, for live runs and offline views
    assert paper().sensing_delay_s == 900.0
    sc = scenario.parse(GOOD.replace("[links.sensing]\ndelay = 900.0", "[links.sensing]\ndelay = 60.0"), "x.toml")
    assert sc.sensing_delay_s == 60.0
    old = GOOD.replace("[perception]\n", "[perception]\nsensing_delay_s = 900.0\n")
    with pytest.raises(scenario.ScenarioError, match="moved to links.sensing.delay"):
        scenario.parse(old, "x.toml")


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "physical.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)


@pytest.mark.parametrize("text, key", [
    (GOOD.replace("[clusters]\ncount = 5", "[clusters]\ncuont = 5"), "clusters.cuont"),  # unknown key
    (GOOD.replace("altitude_m = 50.0", "altitude_m = [50]"), "radio.altitude_m"),  # wrong type
    (GOOD.replace("count = 52", "count = 0"), "users.count"),  # out of range
    ("[scenario\nname = 1", "invalid TOML"),  # invalid TOML
])
def test_cli_exit_2_one_line(tmp_path, text, key):
    p = _write(tmp_path, text)
    r = _cli("--scenario", str(p), "--check")
    assert r.returncode == 2
    assert key in r.stderr and str(p) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


def test_cli_missing_file_and_check_ok(tmp_path):
    r = _cli("--scenario", str(tmp_path / "none.toml"), "--check")
    assert r.returncode == 2 and "no such file" in r.stderr
    ok = _cli("--scenario", str(PAPER), "--check")
    assert ok.returncode == 0 and "ok" in ok.stdout


def test_all_shipped_scenarios_load():
    for p in sorted((ROOT / "scenarios").glob("*.toml")):
        scenario.load(p)
        scenario.load(p, role="twin")


def test_extends_stays_inside_the_allowed_trees(tmp_path, monkeypatch):
    """`extends` resolves relative to its file and only inside the scenario's own directory or the
    search path (the project's scenarios/, DRONETWIN_SCENARIO_PATH); a top-level `extends` says
    where it belongs; a loop is refused.  Each error names the file and the key."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "base.toml").write_text(GOOD)
    here = tmp_path / "here"
    here.mkdir()
    cases = {
        "escape.toml": ('[scenario]\nextends = "../../../../../../etc/passwd"\n', "lies outside"),
        "sideways.toml": ('[scenario]\nextends = "../outside/base.toml"\n', "lies outside"),
        "top.toml": ('extends = "paper.toml"\n', r"belongs in the \[scenario\] table"),
        "loop.toml": ('[scenario]\nextends = "loop.toml"\n', "a loop"),
    }
    for name, (text, message) in cases.items():
        p = _write(here, text, name)
        with pytest.raises(scenario.ScenarioError, match=message) as err:
            scenario.load(p)
        assert str(p) in str(err.value) and "extends" in str(err.value)
        r = _cli("--scenario", str(p), "--check")
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "extends" in r.stderr
    # the project's scenarios are on the search path, from anywhere
    ok = _write(here, f'[scenario]\nextends = "{PAPER}"\nname = "mine"\n', "ok.toml")
    assert scenario.load(ok).scenario.name == "mine"
    # a documented search-path entry lets a scenario reach another tree
    monkeypatch.setenv("DRONETWIN_SCENARIO_PATH", str(outside))
    assert scenario.load(here / "sideways.toml").clusters.count == 5


def test_one_key_changes_only_the_draws_it_names():
    """Each world component has its own random stream: announcing requests at once (lead 0,
    which skips the lead draw) leaves wind, sites, users and request times unchanged; only the
    announcement times change.  Likewise, perception noise on request times leaves the wind
    noise unchanged."""
    from physical.world import View, make_world

    sc = paper()
    no_lead = sc.with_overrides(users={"announce_lead_s": 0.0})
    for seed in range(5):
        a, b = make_world(sc, seed), make_world(no_lead, seed)
        np.testing.assert_array_equal(a.wind.values, b.wind.values)
        np.testing.assert_array_equal(a.user_xy, b.user_xy)
        np.testing.assert_array_equal(a.request_t, b.request_t)
        np.testing.assert_array_equal(a.transfer_s, b.transfer_s)
        np.testing.assert_array_equal(b.announce_t, b.request_t)
        assert not np.array_equal(a.announce_t, b.announce_t)
        v1 = View.snapshot(a, 100.0, wind_noise=2.0, time_noise=0.0, rng=np.random.default_rng(3))
        v2 = View.snapshot(a, 100.0, wind_noise=2.0, time_noise=600.0, rng=np.random.default_rng(3))
        np.testing.assert_array_equal(v1.wind.values, v2.wind.values)
        assert not np.array_equal(v1.req_t, v2.req_t)
