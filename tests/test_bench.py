"""The bench scripts run: each answers --help; the fleet planning bench (docs/learning.md)
prints its table; and the bridge bench (documented in docs/bridge.md) measures both paths
through real zenoh sessions and prints its table, with every ping of the signed link delivered
and none refused."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from tests.live_fixtures import ROOT

BENCHES = sorted(p.name for p in (ROOT / "bench").glob("bench_*.py"))


@pytest.mark.parametrize("name", BENCHES)
def test_every_bench_answers_help(name):
    r = subprocess.run([sys.executable, f"bench/{name}", "--help"], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and "usage" in r.stdout.lower(), r.stderr[-2000:]


@pytest.mark.parametrize("extra", [[], ["--unsigned"]])
def test_bridge_bench_measures_both_paths(extra):
    r = subprocess.run([sys.executable, "bench/bench_bridge.py", "--rounds", "100", "--burst", "200", *extra],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rows = {m.group(1).strip(): [float(x) for x in m.group(2).split()]
            for m in re.finditer(r"^(raw zenoh put/sub|faulty link, no fault|ratio link/raw)\s+(.+)$", r.stdout, re.M)}
    assert set(rows) == {"raw zenoh put/sub", "faulty link, no fault", "ratio link/raw"}, r.stdout
    assert all(len(v) == 3 and all(x > 0 for x in v) for v in rows.values())
    m = re.search(r"link counters: sent=(\d+) delivered=(\d+), refused=(\d+)", r.stdout)
    assert m and int(m.group(1)) == int(m.group(2)) > 0 and int(m.group(3)) == 0, r.stdout


def test_fleet_planning_bench_times_both_plans():
    """docs/learning.md's bench (on one world): a row per fleet size with both times, their
    ratio, and the replan never below the plan it starts from."""
    r = subprocess.run([sys.executable, "bench/bench_fleet_planning.py", "--worlds", "1"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rows = re.findall(r"^\s+([234])\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)x\s+(yes|NO)$", r.stdout, re.M)
    assert [x[0] for x in rows] == ["2", "3", "4"] and all(x[4] == "yes" and float(x[2]) > 0 for x in rows), r.stdout
