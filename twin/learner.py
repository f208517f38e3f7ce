"""One DBS as the twin learns it: its demonstrations (and only its own), its GAIL trainer, its air
link, the telemetry that waits for an answer, and its part of the state directory.

On disk (``dir``: the state directory for a fleet of one, ``STATE/dbs<id>/`` in a fleet):
``demos.bin`` (:class:`twin.store.DemoStore`, records made by :func:`demo_record`), ``ckpt/``
(the trainer's checkpoint, ``policy.pt`` its TorchScript export, ``pattern.json`` what the
predictor had learned; written as ``ckpt.new`` and renamed into place, the previous one kept as
``ckpt.old`` until then), ``metrics.csv`` (one line per epoch).
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import threading
from pathlib import Path
from typing import Callable

import numpy as np

from bridge.link import FaultyLink
from bridge.messages import Demonstration, Limits, Telemetry
from learning.experts import Demo
from learning.gail import GailTrainer

from .store import DemoStore

#: the columns of ``metrics.csv``
METRICS = ["epoch", "demos", "expert_agreement", "disc_acc", "disc_reward", "episode_length", "wall_s"]


def demo_record(msg: Demonstration, obs=None, masks=None) -> dict:
    """The stored record of a demonstration: the decisions as the twin encoded them (``obs``,
    ``masks``; default the DBS's own encoding) and the states they were made in."""
    return {"dbs": msg.dbs, "flight": msg.flight, "world_seed": msg.world_seed,
            "obs": msg.observations if obs is None else np.asarray(obs, float).tolist(),
            "actions": msg.actions, "masks": msg.masks if masks is None else np.asarray(masks, int).tolist(),
            "times": msg.times, "energies": msg.energies, "served": msg.served, "seed": msg.world_seed}


def record_demo(rec: dict) -> Demo:
    return Demo.from_msg({"obs": rec["obs"], "actions": rec["actions"], "masks": rec["masks"],
                          "seed": rec.get("seed", -1)})


def record_check(limits: Limits, d: int) -> Callable[[dict], bool]:
    """A stored record is sound if it is a demonstration of DBS d this scenario's twin could
    have accepted (the same checks as on the wire)."""
    def ok(rec: dict) -> bool:
        Demonstration(dbs=rec["dbs"], flight=rec["flight"], world_seed=rec["world_seed"], nodes=rec["actions"],
                      observations=rec["obs"], actions=rec["actions"], masks=rec["masks"]).validate(limits)
        if rec["dbs"] != d:
            raise ValueError(f"a demonstration of DBS {rec['dbs']} in DBS {d}'s store")
        return True

    return ok


class Learner:
    """The twin's imitation of DBS ``index``.  ``say(text)``: a line for the user (the process
    names the DBS in a fleet)."""

    def __init__(self, index: int, dir: Path, up: FaultyLink, down: FaultyLink, trainer: GailTrainer,
                 store: DemoStore, say: Callable[[str], None]):
        self.index, self.dir, self.up, self.down = index, Path(dir), up, down
        self.trainer, self.store, self.say = trainer, store, say
        self.pending: dict[tuple[int, int], Telemetry] = {}  # (flight, step) -> telemetry to answer
        self.answered: set = set()
        self.last_train_t = -float("inf")
        self._lock = threading.Lock()

    def ckpt_dir(self) -> Path:
        return self.dir / "ckpt"

    # ------------------------------------------------------------------ telemetry to answer
    def wait_answer(self, msg: Telemetry) -> None:
        with self._lock:
            self.pending[(msg.flight, msg.step)] = msg

    def take_pending(self) -> list[tuple[tuple[int, int], Telemetry]]:
        """The telemetry waiting for an answer, oldest first (taken: it waits no more)."""
        with self._lock:
            out = sorted(self.pending.items())
            self.pending.clear()
        return out

    def forget_before(self, flight: int) -> None:
        with self._lock:
            self.answered = {k for k in self.answered if k[0] >= flight}

    # ------------------------------------------------------------------ on disk
    def restore(self) -> Path | None:
        """Reload the checkpoint (``ckpt/``, else ``ckpt.old`` if a crash came between the two
        renames) and the stored demonstrations not in it; -> the checkpoint used (or None)."""
        ck = self.ckpt_dir()
        if not (ck / "checkpoint.pt").exists() and (self.dir / "ckpt.old" / "checkpoint.pt").exists():
            ck = self.dir / "ckpt.old"
        n_ck = 0
        found = (ck / "checkpoint.pt").exists()
        if found:
            self.trainer.load(ck)
            n_ck = len(self.trainer.demos)
            self.say(f"restored checkpoint at epoch {self.trainer.epoch} ({n_ck} demonstrations in it)")
        recs = self.store.records
        if len(recs) > n_ck:
            self.trainer.add_demonstrations([record_demo(r) for r in recs[n_ck:]])
        self.say(f"{len(recs)} stored demonstrations reloaded")
        return ck if found else None

    def checkpoint(self, pattern: dict) -> None:
        """Write the checkpoint atomically, with the policy's TorchScript export and ``pattern``
        (the predictor's state) as ``pattern.json``."""
        new, cur, old = self.dir / "ckpt.new", self.ckpt_dir(), self.dir / "ckpt.old"
        shutil.rmtree(new, ignore_errors=True)
        self.trainer.save(new)
        self.trainer.export_torchscript(new / "policy.pt")
        (new / "pattern.json").write_text(json.dumps(pattern))
        shutil.rmtree(old, ignore_errors=True)
        if cur.exists():
            os.replace(cur, old)
        os.replace(new, cur)
        shutil.rmtree(old, ignore_errors=True)

    def log_metrics(self, m: dict, wall: float) -> None:
        """One line of ``metrics.csv`` for an epoch's metrics ``m``, and the line said."""
        path = self.dir / "metrics.csv"
        new = not path.exists()
        nan = float("nan")
        with open(path, "a", newline="") as fh:
            w = csv.writer(fh)
            if new:
                w.writerow(METRICS)
            w.writerow([m.get("epoch"), len(self.trainer.demos), f"{m.get('expert_agreement', nan):.4f}",
                        f"{m.get('disc_acc', nan):.4f}", f"{m.get('disc_reward', nan):.4f}",
                        f"{m.get('episode_length', nan):.3f}", f"{wall:.3f}"])
        self.say(f"epoch {m.get('epoch')} demos {len(self.trainer.demos)} expert agreement "
                 f"{m.get('expert_agreement', nan):.3f} discriminator accuracy {m.get('disc_acc', nan):.3f} "
                 f"({wall:.1f} s)")


class SeqFile:
    """The last actuation sequence number, on disk (``STATE/seq``, fsync'd and renamed into place),
    so that a restarted twin's actuations are not taken for replays."""

    def __init__(self, path: Path):
        self.path = Path(path)

    def read(self) -> int:
        try:
            return int(self.path.read_text().strip() or 0)
        except (FileNotFoundError, ValueError):
            return 0

    def write(self, seq: int) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w") as fh:
            fh.write(str(seq))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)
