"""Small statistics helpers (no scipy needed)."""

from __future__ import annotations

import math
from typing import Iterable

import numpy as np

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float | None, float | None]:
    """Wilson score interval for a binomial proportion (95% by default)."""
    if n <= 0:
        return None, None
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)
    hi = 1.0 if successes >= n else min(1.0, centre + half)
    return lo, hi


_KEYS = ("count", "mean", "std", "min", "p50", "p90", "p95", "p99", "max")


def summarize(values: Iterable[float]) -> dict[str, float | int | None]:
    """count, mean, std (population), min, p50/p90/p95/p99 (linear), max; NaNs dropped."""
    a = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=np.float64)
    a = a[~np.isnan(a)] if a.size else a
    if a.size == 0:
        return {k: (0 if k == "count" else None) for k in _KEYS}
    q = np.percentile(a, [50, 90, 95, 99])
    return {
        "count": int(a.size), "mean": float(a.mean()), "std": float(a.std()),
        "min": float(a.min()), "p50": float(q[0]), "p90": float(q[1]), "p95": float(q[2]),
        "p99": float(q[3]), "max": float(a.max()),
    }
