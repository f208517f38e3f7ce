"""The evaluation's statistics and their formatting: t-intervals over flights and over training
seeds, paired ratios, bootstrap intervals, epochs to converge."""

from __future__ import annotations

import numpy as np


def epochs_to_converge(curve: list[tuple[int, float]], frac: float = 0.95) -> float:
    """Epoch at which the utility reaches ``frac`` of the curve's final plateau (the mean of its
    last three evaluations) for good: from the first evaluation at which it stays at least that
    high, interpolated linearly back to where the line from the evaluation before crosses the
    target (so the answer is not a multiple of the evaluation step)."""
    ep = np.array([c[0] for c in curve], float)
    u = np.array([c[1] for c in curve], float)
    target = frac * float(np.mean(u[-3:]))
    for i in range(len(u)):
        if np.all(u[i:] >= target):
            if i == 0:
                return float(ep[0])
            return float(ep[i - 1] + (target - u[i - 1]) / (u[i] - u[i - 1]) * (ep[i] - ep[i - 1]))
    return float(ep[-1])


# ---------------------------------------------------------------------------- statistics
def mean_ci(x, level: float = 0.95) -> tuple[float, float, float]:
    """Mean and a t-based confidence interval (lo, hi); no interval (NaN) from a single value."""
    from scipy import stats

    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(x.mean())
    if len(x) < 2:
        return m, float("nan"), float("nan")
    h = float(stats.t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
    return m, m - h, m + h


def seed_ci(per_seed: list) -> tuple[float, float, float]:
    """Mean with a 95% interval: t across training seeds (the mean of each seed's flights) when
    there are at least 3 seeds, else t across the pooled flights."""
    per_seed = [np.asarray(x, float) for x in per_seed]
    if len(per_seed) >= 3:
        return mean_ci([x.mean() for x in per_seed])
    return mean_ci(np.concatenate(per_seed))


def seed_ratio(num_per_seed: list, den_per_seed: list) -> tuple[float, float, float]:
    """mean(num) / mean(den) on the same worlds with a 95% interval: t across training seeds
    (each seed's ratio of its flights' means) when there are at least 3 seeds, else the paired
    bootstrap over the pooled flights (:func:`paired_ratio`), as :func:`seed_ci` does for means."""
    num = [np.asarray(x, float) for x in num_per_seed]
    den = [np.asarray(x, float) for x in den_per_seed]
    if len(num) >= 3:
        return mean_ci([a.mean() / max(b.mean(), 1e-12) for a, b in zip(num, den)])
    return paired_ratio(np.concatenate(num), np.concatenate(den))


def bootstrap_ci(x, fn=np.mean, n: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    x = np.asarray(x, float)
    rng = np.random.default_rng(seed)
    if len(x) < 2:
        v = float(fn(x)) if len(x) else float("nan")
        return v, v, v
    bs = np.array([fn(x[rng.integers(0, len(x), len(x))]) for _ in range(n)])
    a = (1 - level) / 2
    return float(fn(x)), float(np.quantile(bs, a)), float(np.quantile(bs, 1 - a))


def paired_ratio(num, den, level: float = 0.95) -> tuple[float, float, float]:
    """mean(num) / mean(den) over flights flown on the same worlds, with a bootstrap interval
    resampling the flights (the pairs) together."""
    num, den = np.asarray(num, float), np.asarray(den, float)

    def ratio(i):
        i = i.astype(np.int64)
        return float(num[i].mean() / max(den[i].mean(), 1e-12))

    return bootstrap_ci(np.arange(len(num)), ratio, level=level)


def fmt_pct(x: float, sign: bool = False, unit: str = "%") -> str:
    """A fraction as a whole percentage (an int: one that rounds to 0 prints 0%, not -0%)."""
    if x != x:
        return "undefined"
    v = round(100 * x)
    return (f"{v:+d}" if sign and v else f"{v:d}") + unit


def fmt_ci(t: tuple[float, float, float], digits: int = 3) -> str:
    m, lo, hi = t
    if lo != lo:  # NaN: one value (mean_ci)
        return f"{m:.{digits}f} (one value: no interval)"
    return f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"
