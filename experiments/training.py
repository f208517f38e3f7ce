"""Offline training and scoring for the experiments: PPO (with the intent) and GAIL (from
planner demonstrations) trained with the learning package's trainers on a method's view, and
policies scored on held-out worlds."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .methods import perception_of
from .output import UsageError, did_work, log, progress_bar


def held_out_on(scenario: str | Path, seeds, policy: str | Path, perception=None) -> np.ndarray:
    """The utilities of a TorchScript policy flown offline (learning.evaluate) on the worlds
    ``seeds`` of a scenario, seen with ``perception`` (a ``physical.perception.Perception``): what
    the same policy scores on the worlds a live run flew, for the live vs held-out gap."""
    from learning.evaluate import evaluate_act
    from learning.vec_env import WorldPool
    from physical.policy_file import load_torchscript
    from physical.scenario import load

    sc = load(scenario, role="physical")
    pool = WorldPool(sc, [int(s) for s in seeds], perception, sc.intent.weights)
    return evaluate_act(load_torchscript(policy, sc.clusters.count), pool)


def twin_view(scenario: str | Path, ckpt_dir: str | Path):
    """The view a live twin restored from ``ckpt_dir`` decides on: the backhaul, and the
    forecast of the pattern its predictor had learned (twin.offline.OfflineTwin)."""
    from physical.scenario import load
    from twin.offline import OfflineTwin

    return OfflineTwin.from_checkpoint(load(scenario, role="physical"), load(scenario, role="twin"), ckpt_dir).view()


# ---------------------------------------------------------------------------- offline training
@dataclass
class TrainSpec:
    epochs: int = 50
    steps_per_epoch: int = 4000
    train_worlds: int = 4096
    eval_every: int = 5
    eval_seeds: int = 200
    demos: int = 500


def train(algo: str, scenario: str | Path, out: Path, seed: int, spec: TrainSpec, progress: str = "",
          on_epoch: Callable[[Any, int], None] | None = None, perception: str = "truth", dbs: int = 0) -> dict:
    """Train PPO (with the intent) or GAIL (from planner demonstrations, twin role) with the
    learning package's trainers, deciding on ``perception`` (:func:`perception_of`: trained on
    the view it will fly on); evaluate on the held-out worlds, seen the same way, every
    ``eval_every`` epochs.  ``dbs``: PPO for DBS ``dbs`` of the scenario's fleet, alone.
    Writes ``curve.csv``, ``checkpoint.pt`` and ``policy.pt`` into ``out``.  Returns
    ``{"policy", "ckpt_dir", "curve": [(epoch, utility)], "wall_s"}``."""
    import csv

    from learning.evaluate import eval_pool, evaluate_act
    from learning.experts import expert_demos
    from learning.gail import GAILConfig, GailTrainer
    from learning.ppo import PPOConfig, PPOTrainer
    from physical.scenario import load

    did_work()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = load(scenario, role="physical")
    pcfg = dataclasses.replace(PPOConfig(), epochs=spec.epochs, steps_per_epoch=spec.steps_per_epoch,
                               train_worlds=spec.train_worlds)
    t0 = time.monotonic()
    seen = perception_of(sc, perception)
    if algo == "ppo":
        tr = PPOTrainer(sc, pcfg, seed=seed, perception=seen, dbs=dbs)
    elif algo == "gail":
        tr = GailTrainer(load(scenario, role="twin"), GAILConfig(ppo=pcfg), seed=seed)
        tr.add_demonstrations(expert_demos(sc, n=spec.demos))
    else:
        raise UsageError(f"unknown algorithm {algo!r}")
    pool = eval_pool(sc, spec.eval_seeds, seen, dbs=dbs if algo == "ppo" else 0)
    curve = [(0, float(evaluate_act(tr.policy_act, pool).mean()))]
    bar = progress_bar(total=spec.epochs, initial=tr.epoch, desc=f"{progress}{algo} seed {seed}", unit="epoch")
    while tr.epoch < spec.epochs:
        tr.train_epoch()
        bar.update()
        if on_epoch is not None:
            on_epoch(tr, tr.epoch)
        if tr.epoch % spec.eval_every == 0 or tr.epoch == spec.epochs:
            curve.append((tr.epoch, float(evaluate_act(tr.policy_act, pool).mean())))
            log(f"{progress}{algo} seed {seed}: epoch {tr.epoch}/{spec.epochs} held-out utility {curve[-1][1]:.4f}")
    bar.close()
    tr.save(out)
    tr.export_torchscript(out / "policy.pt")
    with open(out / "curve.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["epoch", "eval_utility"])
        w.writerows(curve)
    return {"policy": str(out / "policy.pt"), "ckpt_dir": str(out), "curve": curve, "wall_s": time.monotonic() - t0}
