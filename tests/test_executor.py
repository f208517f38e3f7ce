"""Where the experiments' units run (experiments/executor.py): the same seeds give byte-identical
CSVs and numbers serial, in local worker processes and on a real Ray cluster started here; a
unit that dies is retried once and one that fails twice is reported while the others are done;
bad input is one line and exit code 2."""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FIG = "fig6_reliability"


def _experiments(out: Path, *extra: str, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "experiments", "fig6", "--quick", "--out", str(out), *extra], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "OMP_NUM_THREADS": "1", **(env or {})})


def _outputs(out: Path) -> dict[str, bytes]:
    d = out / FIG
    files = sorted(p for p in d.iterdir() if p.suffix in (".csv", ".json"))
    assert {p.name for p in files} >= {"flights.csv", "utility_vs_portion.csv", "numbers.json"}
    return {p.name: p.read_bytes() for p in files}


@contextmanager
def ray_cluster():
    """A Ray head node on this machine (``ray start --head --block``: loopback address, no
    dashboard, no usage reports, its own token and temporary directory); yields its address and
    the environment a driver needs to join it."""
    tmp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's socket paths live under it
    token = tmp / "token"
    token.write_text(secrets.token_hex(32))
    from experiments.output import free_port

    port = free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_TOKEN_PATH": str(token)}
    p = subprocess.Popen([str(Path(sys.executable).parent / "ray"), "start", "--head", "--block", f"--port={port}",
                          "--node-ip-address=127.0.0.1", "--num-cpus=2", "--include-dashboard=false",
                          "--disable-usage-stats", f"--temp-dir={tmp / 't'}"],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        seen = []
        deadline = time.monotonic() + 120
        for line in p.stdout:
            seen.append(line)
            if "Ray runtime started" in line or "--block" in line and "running" in line.lower():
                break
            assert time.monotonic() < deadline, "".join(seen)
        assert p.poll() is None, "".join(seen)
        yield f"127.0.0.1:{port}", {"RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_TOKEN_PATH": str(token)}
    finally:
        try:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(60)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


ONE_MODEL = ("--methods", "ppo,ppo_delayed")
"""The fewest units that still prove identity: one PPO model trained, then each portion's live
flights of the methods flying it (and brute force)."""


def test_serial_local_and_a_ray_cluster_give_the_same_bytes(tmp_path):
    """One small sweep (Fig. 6 at the quick size for two methods: one model, then six live runs)
    three times: every CSV and numbers.json is the same byte for byte."""
    serial = _experiments(tmp_path / "serial", "--executor", "serial", *ONE_MODEL)
    assert serial.returncode == 0, serial.stderr[-3000:]
    local = _experiments(tmp_path / "local", "--executor", "local", "--jobs", "2", *ONE_MODEL)
    assert local.returncode == 0, local.stderr[-3000:]
    assert "executor local: 2 worker processes" in local.stderr
    with ray_cluster() as (address, env):
        on_ray = _experiments(tmp_path / "ray", "--executor", f"ray:{address}", *ONE_MODEL, env=env)
    assert on_ray.returncode == 0, on_ray.stderr[-3000:]
    assert "(run_unit pid=" in on_ray.stderr  # the units' log lines came from Ray's workers
    want = _outputs(tmp_path / "serial")
    assert _outputs(tmp_path / "local") == want
    assert _outputs(tmp_path / "ray") == want
    assert {r.split(",")[2] for r in want["flights.csv"].decode().splitlines()[1:]} == {"brute_force", "ppo",
                                                                                       "ppo_delayed"}


# units for the executor's own tests: module-level, so that worker processes import them
def _dies_once(ctx, item):
    marker = Path(ctx.out) / f"died_{item}"
    if item == 1 and not marker.exists():
        marker.write_text("x")
        if os.environ.get("DRONETWIN_NO_BARS"):  # in a worker process: the process dies
            os._exit(3)
        raise RuntimeError("unit one fell over")  # in this process: it raises
    return item * 10


def _two_is_broken(ctx, item):
    if item == 2:
        raise RuntimeError("unit two is broken")
    (Path(ctx.out) / f"done_{item}").write_text("x")
    return item


@pytest.mark.parametrize("where", ["serial", "local"])
def test_a_unit_that_dies_is_retried_once_and_one_that_fails_twice_is_reported(tmp_path, capsys, where):
    """A unit that raises (serial) or kills its worker (local) is retried once.  A dead worker
    breaks the pool, so the other unit in flight then (if it had not finished yet) is retried too:
    the pool cannot tell which of them died."""
    from experiments.common import SIZES, Context
    from experiments.executor import UnitsFailed, parse

    ex = parse(where, None if where == "serial" else 2)
    ctx = Context(SIZES["quick"], tmp_path / "run", executor=ex)
    try:
        assert ctx.map(_dies_once, [0, 1, 2, 3], "dying") == [0, 10, 20, 30]
        died = ex.sweep.retried
        assert (died == 1 if where == "serial" else died in (1, 2)) and ex.sweep.failed == 0
        with pytest.raises(UnitsFailed, match="1 of 4 units of broken failed twice"):
            ctx.map(_two_is_broken, [0, 1, 2, 3], "broken")
        assert sorted(p.name for p in (tmp_path / "run").glob("done_*")) == ["done_0", "done_1", "done_3"]
        assert ex.sweep.retried == died + 1 and ex.sweep.failed == 1
    finally:
        ex.close()
    err = capsys.readouterr().err
    assert err.count("retrying it once") == died + 1
    assert "unit test_executor._dies_once(1): " in err
    assert "unit failed twice, left out: test_executor._two_is_broken(2): RuntimeError: unit two is broken" in err


def test_a_worker_that_cannot_see_the_run_directory_says_so(tmp_path):
    from experiments.common import SIZES, SCENARIO_SETS
    from experiments.executor import ContextSpec, NotShared, run_unit

    spec = ContextSpec(SIZES["quick"], tmp_path, None, SCENARIO_SETS["paper"], "0123456789abcdef")
    with pytest.raises(NotShared, match="is not visible on .*filesystem every node mounts"):
        run_unit(spec, _two_is_broken, 0, {})


def test_ray_missing_is_one_line_and_exit_2(monkeypatch):
    from experiments.executor import parse
    from experiments.output import UsageError

    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    with pytest.raises(UsageError, match=r"Ray is not installed \(pip install -e '\.\[cluster\]'\)"):
        parse("ray", None)._start()


@pytest.mark.parametrize("args", [["--executor", "bogus"], ["--jobs", "0"], ["--executor", "serial", "--jobs", "2"],
                                  ["--executor", "ray:"], ["--executor", "ray", "--jobs", "2"], ["--jobs", "x"]])
def test_bad_executor_input_is_one_line_and_exit_2(tmp_path, args):
    p = _experiments(tmp_path / "run", *args, timeout=60)
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert p.stderr.startswith(("experiments: error: --executor", "experiments: error: --jobs",
                                "python -m experiments: error: argument --jobs")), p.stderr
