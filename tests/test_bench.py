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


def test_fleet_decisions_bench_prints_the_scaling_and_quality_tables():
    """docs/learning.md's bench of the realtime twin's decision path, at its smallest: a row per
    fleet size and plan (one DBS: at once only) with integer counts, answer times in order, and
    the plan quality row with each interval around its mean; only the rows that make the plan
    ahead answer from it."""
    r = subprocess.run([sys.executable, "bench/bench_fleet_decisions.py", "--flights", "1", "--sizes", "1,2",
                        "--full-upto", "2", "--quality-sizes", "2", "--worlds", "2"], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    rows = re.findall(r"^\s+([12])\s+(at once|ahead)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+(\d+)\s+(\d+)"
                      r"\s+(\d+)\s+(\d+)\s+(\d+)\s+([\d.]+) \[([\d.]+), ([\d.]+)\]$", r.stdout, re.M)
    assert [(x[0], x[1]) for x in rows] == [("1", "at once"), ("2", "at once"), ("2", "ahead")], r.stdout
    for x in rows:
        p50, p99, mx = float(x[3]), float(x[4]), float(x[5])
        assert int(x[2]) > 0 and 0 <= p50 <= p99 <= mx and float(x[13]) <= float(x[12]) <= float(x[14]), x
    assert rows[0][7] == rows[0][8] == rows[0][9] == rows[0][10] == "0"  # one DBS: nothing cut, shared, ahead
    assert int(rows[1][8]) >= 1  # the launch: the second DBS answered from the first's plan
    assert rows[1][9] == "0"  # at once: nothing made ahead to answer from
    q = re.search(r"^\s+2((?:\s+[\d.]+ \[[\d.]+, [\d.]+\]){5})$", r.stdout, re.M)
    assert q, r.stdout
    cells = [tuple(map(float, re.findall(r"[\d.]+", c))) for c in re.findall(r"[\d.]+ \[[\d.]+, [\d.]+\]", q.group(1))]
    assert len(cells) == 5 and all(lo <= m <= hi for m, lo, hi in cells), cells
