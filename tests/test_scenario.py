"""Scenario schema, role-aware loading and the CLI's exit code 2 on bad input."""

import subprocess
import sys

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
