"""The ``learning`` command as a user meets it: bad input is one line on stderr and exit 2,
``--help`` is complete, ``evaluate --json``, progress bars only on a terminal, and a run
killed with SIGKILL resumes with every epoch's metrics row once and its wall time going on."""

import csv
import fcntl
import json
import os
import pty
import select
import signal
import struct
import subprocess
import sys
import termios
import time

import numpy as np
import pytest

from tests.model_fixtures import PAPER, ROOT, paper

CLUSTERS10 = ROOT / "scenarios" / "clusters10.toml"
TINY = ["--steps-per-epoch", "64", "--train-worlds", "16", "--eval-seeds", "4"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def learning(*args, timeout=120, **kw):
    return subprocess.run([sys.executable, "-m", "learning.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, env=ENV, timeout=timeout, **kw)


def one_line_error(r, *names):
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("learning") and ": error: " in lines[0] and "Traceback" not in r.stderr
    for n in names:
        assert str(n) in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def run5(tmp_path_factory):
    """A tiny PPO run on the 5-cluster paper scenario: checkpoint.pt, policy.pt, metrics.csv."""
    out = tmp_path_factory.mktemp("ppo5")
    r = learning("train", "ppo", "--scenario", PAPER, "--out", out, "--epochs", "2", "--eval-every", "1", *TINY)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def clusters7(tmp_path_factory):
    """The 7-cluster point of the clusters10 sweep (physical.scenario.cluster_variant) as a file."""
    from physical.scenario import cluster_variant, load

    w = cluster_variant(load(CLUSTERS10), 7).intent.weights
    p = tmp_path_factory.mktemp("c7") / "c7.toml"
    p.write_text(f'[scenario]\nextends = "{CLUSTERS10}"\nname = "c7"\n[clusters]\ncount = 7\n'
                 f"[physical.intent]\nweights = {[float(x) for x in w]}\n")
    return p


@pytest.mark.parametrize("argv, names", [
    (["evaluate", "--scenario", PAPER, "--policy", "greedy", "--seeds", "x"],
     ["argument --seeds: expected an integer, got 'x'"]),
    (["evaluate", "--scenario", PAPER, "--policy", "greedy", "--seeds", "200000"],
     ["--seeds", "200000", "held-out range is 100000 worlds", "training range"]),
    (["solve", "--scenario", PAPER, "--seed", "-1"], ["argument --seed", "must be >= 0"]),
    (["train", "ppo", "--scenario", PAPER, "--out", "x", "--eval-every", "0"], ["--eval-every", ">= 1"]),
    (["train", "sac", "--scenario", PAPER, "--out", "x"], ["invalid choice: 'sac'"]),
    (["evaluate", "--scenario", PAPER], ["--policy"]),
    (["evaluate", "--scenario", PAPER, "--policy", "greedy", "--seed", "3"], ["unrecognized arguments: --seed 3"]),
    (["frobnicate"], ["invalid choice"]),
])
def test_argument_errors_are_one_line(argv, names):
    one_line_error(learning(*argv), *names)


def test_bad_files_and_checkpoints_are_one_line(tmp_path, run5, clusters7):
    bad = tmp_path / "bad.pt"
    bad.write_text("not TorchScript\n")
    one_line_error(learning("evaluate", "--scenario", PAPER, "--policy", bad), "--policy", bad, "not a TorchScript")
    msg = one_line_error(learning("evaluate", "--scenario", PAPER, "--policy", run5 / "checkpoint.pt"),
                         "--policy", run5 / "checkpoint.pt")
    assert "not a TorchScript" in msg and "policy.pt" in msg
    msg = one_line_error(learning("evaluate", "--scenario", clusters7, "--policy", run5 / "policy.pt"),
                         "--policy", run5 / "policy.pt")
    assert "5 clusters" in msg and "7 clusters" in msg
    afile = tmp_path / "afile"
    afile.write_text("")
    one_line_error(learning("train", "ppo", "--scenario", PAPER, "--out", afile, "--epochs", "1", *TINY),
                   "--out", afile, "not a directory")
    before = (run5 / "metrics.csv").read_text()
    one_line_error(learning("train", "gail", "--scenario", PAPER, "--out", run5, "--resume", "--epochs", "3", *TINY),
                   "--resume", run5 / "checkpoint.pt", "PPO", "GAIL")
    one_line_error(learning("train", "ppo", "--scenario", clusters7, "--out", run5, "--resume", "--epochs", "3",
                            *TINY), "--resume", run5 / "checkpoint.pt", "5 clusters", clusters7, "has 7")
    assert (run5 / "metrics.csv").read_text() == before  # refused before anything was touched
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "checkpoint.pt").write_text("junk")
    one_line_error(learning("train", "ppo", "--scenario", PAPER, "--out", junk, "--resume", *TINY),
                   "--resume", junk / "checkpoint.pt", "not a readable checkpoint")


def test_help_is_complete():
    from learning.cli import build_parser

    ap = build_parser()
    subs = next(a for a in ap._actions if a.__class__.__name__ == "_SubParsersAction").choices
    for p in [ap, *subs.values()]:
        d = p.description or ""
        assert d[:1].isupper() and d.endswith("."), (p.prog, d)
        for a in p._actions:
            if a.dest not in ("help", "cmd"):
                assert a.help and a.help.strip(), (p.prog, a.dest)
    r = learning("train", "--help")
    assert r.returncode == 0 and "--steps-per-epoch" in r.stdout and r.stderr == ""


def test_eval_limit_is_the_held_out_range():
    from learning.cli import EVAL_WORLDS
    from learning.vec_env import TRAIN_OFFSET, eval_seeds

    sc = paper()
    assert eval_seeds(sc, EVAL_WORLDS)[-1] < sc.scenario.seed + TRAIN_OFFSET
    with pytest.raises(ValueError):
        eval_seeds(sc, EVAL_WORLDS + 1)


def test_evaluate_json_is_one_object_and_the_numbers(run5):
    from learning.evaluate import eval_pool, evaluate_act
    from physical.policy_file import load_torchscript

    r = learning("evaluate", "--scenario", PAPER, "--policy", run5 / "policy.pt", "--seeds", "7", "--json")
    assert r.returncode == 0 and r.stderr == "", r.stderr  # no bar: stderr is not a terminal
    lines = r.stdout.strip().splitlines()
    assert len(lines) == 1
    res = json.loads(lines[0])
    assert set(res) == {"policy", "scenario", "mean", "se", "n", "seeds", "perception", "wall_s"}
    u = evaluate_act(load_torchscript(run5 / "policy.pt"), eval_pool(paper(), 7))
    assert res["n"] == 7 and res["seeds"] == [0, 6] and res["perception"] == "truth" and res["wall_s"] >= 0
    assert res["mean"] == pytest.approx(u.mean(), abs=1e-12)
    assert res["se"] == pytest.approx(u.std(ddof=1) / np.sqrt(7), abs=1e-12)
    s = json.loads(learning("solve", "--scenario", PAPER, "--seed", "3", "--json").stdout)
    text = learning("solve", "--scenario", PAPER, "--seed", "3").stdout
    assert " -> ".join(["O", *[f"C{k}" for k in s["sequence"]], "O"]) in text and f"{s['utility']:.4f}" in text


def test_chunked_evaluation_equals_one_pool():
    from learning.evaluate import eval_pool, evaluate_baseline, evaluate_held_out

    sc = paper()
    done = []
    u = evaluate_held_out("planner", sc, 9, chunk=4, progress=done.append)
    np.testing.assert_array_equal(u, evaluate_baseline("planner", eval_pool(sc, 9)))
    assert sum(done) == 9
    np.testing.assert_array_equal(evaluate_held_out("greedy", sc, 9, chunk=4),
                                  evaluate_baseline("greedy", eval_pool(sc, 9)))


def test_demonstrations_in_chunks_are_expert_demos():
    from learning.cli import _demonstrations
    from learning.experts import expert_demos

    sc = paper()
    a, b = _demonstrations(sc, 25, chunk=10), expert_demos(sc, n=25)
    assert [d.seed for d in a] == [d.seed for d in b]
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.obs, y.obs)
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.masks, y.masks)


def _on_a_terminal(argv, timeout=120):
    """Run with stderr on a pseudo-terminal; -> (exit code, what the terminal showed)."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # a terminal 100 columns wide
    p = subprocess.Popen([sys.executable, "-m", "learning.cli", *map(str, argv)], stdout=subprocess.DEVNULL,
                         stderr=slave, cwd=ROOT, env=ENV)
    os.close(slave)
    chunks, t_end = [], time.time() + timeout
    try:
        while time.time() < t_end:
            if select.select([master], [], [], 0.5)[0]:
                try:
                    data = os.read(master, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not data:
                    break
                chunks.append(data)
            elif p.poll() is not None:
                break
        return p.wait(timeout=10), b"".join(chunks).decode(errors="replace")
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        os.close(master)


def test_progress_bars_on_a_terminal(tmp_path):
    rc, shown = _on_a_terminal(["evaluate", "--scenario", PAPER, "--policy", "planner", "--seeds", "60"])
    assert rc == 0 and "60/60" in shown and "world/s" in shown and "<" in shown, shown
    rc, shown = _on_a_terminal(["train", "ppo", "--scenario", PAPER, "--out", tmp_path / "t", "--epochs", "3",
                                "--eval-every", "3", *TINY])
    assert rc == 0 and "3/3" in shown and "epoch/s" in shown, shown


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_sigkill_then_resume_keeps_each_epoch_once(tmp_path):
    from learning.ppo import read_checkpoint

    out = tmp_path / "run"
    argv = ["train", "ppo", "--scenario", PAPER, "--out", out, "--eval-every", "10", *TINY]
    p = subprocess.Popen([sys.executable, "-m", "learning.cli", *map(str, argv), "--epochs", "1000"],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT, env=ENV)
    try:
        t_end = time.time() + 90
        while time.time() < t_end and p.poll() is None:  # past the checkpoint of epoch 10, before epoch 20's
            if (out / "metrics.csv").is_file() and len((out / "metrics.csv").read_text().splitlines()) > 13:
                break
            time.sleep(0.02)
        assert p.poll() is None, "the run ended before it could be killed"
        p.send_signal(signal.SIGKILL)
        assert p.wait(timeout=10) == -signal.SIGKILL
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    before = _rows(out / "metrics.csv")
    e_ckpt, m = read_checkpoint(out)["epoch"], int(before[-1]["epoch"])
    assert e_ckpt == 10 and m > e_ckpt  # the epochs after the checkpoint are in the file and will be trained again
    r = learning("train", "ppo", *map(str, argv[2:]), "--epochs", str(m + 3), "--resume")
    assert r.returncode == 0, r.stderr
    after = _rows(out / "metrics.csv")
    assert [int(x["epoch"]) for x in after] == list(range(1, m + 4))
    assert after[:e_ckpt] == before[:e_ckpt]  # the rows the checkpoint had trained are kept as they were
    wall = [float(x["wall_s"]) for x in after]
    assert all(b >= a for a, b in zip(wall, wall[1:])), wall  # wall_s goes on, it does not restart from 0
    assert wall[e_ckpt] >= wall[e_ckpt - 1] > 0
    assert sorted(q.name for q in out.iterdir()) == ["checkpoint.pt", "config.json", "hyperparameters.json",
                                                      "metrics.csv", "policy.pt"]


def test_train_as_you_fly_trains_and_scores_on_the_view_named(tmp_path):
    """``--perception delayed`` on the DT scenario: the policy is trained and scored on the
    sensing link's view (contact windows), so its last held-out score is what ``evaluate
    --perception delayed`` gives on the same worlds, not the truth's score; and the run says so."""
    dt = ROOT / "scenarios" / "paper_dt.toml"
    r = learning("train", "ppo", "--scenario", dt, "--out", tmp_path, "--epochs", "2", "--eval-every", "2",
                 "--perception", "delayed", *TINY)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "config.json").read_text())["perception"] == "delayed"
    last = float(_rows(tmp_path / "metrics.csv")[-1]["eval_utility"])
    def score(policy, p, n):
        return json.loads(learning("evaluate", "--scenario", dt, "--policy", policy, "--seeds", n,
                                   "--perception", p, "--json").stdout)["mean"]

    assert score(tmp_path / "policy.pt", "delayed", 4) == pytest.approx(last, abs=1e-12)
    # the views differ: the planner on the sensing link's view knows less than on the truth
    assert score("planner", "delayed", 20) < score("planner", "truth", 20)
