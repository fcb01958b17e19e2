"""Small statistics helpers (no scipy needed)."""

from __future__ import annotations

from typing import Iterable

import numpy as np

from laser_train.stats import Z95, wilson_interval  # noqa: F401  (re-exported)


_KEYS = ("count", "mean", "std", "min", "p50", "p90", "p95", "p99", "max")


def summarize(values: Iterable[float]) -> dict[str, float | int | None]:
    """count, mean, std (population), min, p50/p90/p95/p99 (linear), max; NaNs dropped."""
    a = np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=np.float64)
    a = a[~np.isnan(a)] if a.size else a
    if a.size == 0:
        return {k: (0 if k == "count" else None) for k in _KEYS}
    q = np.percentile(a, [50, 90, 95, 99])
    return {
        "count": int(a.size),
        "mean": float(a.mean()),
        "std": float(a.std()),
        "min": float(a.min()),
        "p50": float(q[0]),
        "p90": float(q[1]),
        "p95": float(q[2]),
        "p99": float(q[3]),
        "max": float(a.max()),
    }
