"""Shared helpers for model tests: scenario loading and small random scenarios."""

from pathlib import Path

import numpy as np

from physical import scenario

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


def paper(role="physical"):
    return scenario.load(PAPER, role=role)


def small_scenario(rng: np.random.Generator, n_clusters: int):
    """A random small variant of the paper scenario (sites, weights, battery, lifetime)."""
    sc = paper()
    return sc.with_overrides(
        weights=rng.uniform(0.05, 1.0, size=n_clusters),
        clusters={"count": n_clusters, "site_seed": int(rng.integers(1 << 30)), "min_separation_m": 1500.0},
        users={"count": int(rng.integers(2 * n_clusters, 12 * n_clusters)),
               "lifetime_s": float(rng.choice([0.0, 300.0, 900.0, 3600.0]))},
        dbs={"battery_wh": float(rng.uniform(40.0, 140.0))},
    )
