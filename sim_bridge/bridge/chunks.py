"""The bridge's safety rule for an action chunk: applied only if it has the policy's ``h`` points
(1..``max_chunk_points`` before its identity is known), each with the simulation's ``A`` finite
values in [-1, 1]; anything else is refused whole, with its kind and one line, never applied.
"""

from __future__ import annotations

from typing import Any

import numpy as np


class ChunkRejected(ValueError):
    """A chunk the bridge refuses (``kind``: wrong_size, non_finite, out_of_range, points)."""

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(reason)
        self.kind = kind


def validate_chunk(msg: Any, horizon: int | None, max_points: int, sim: Any) -> list[np.ndarray]:
    """The actions of ``msg`` (a JointTrajectory), checked by ``sim.validate_action``, or
    ChunkRejected(kind, one-line reason)."""
    from sim_bridge.bridge.simulation import ActionRejected

    pts = msg.points
    n = len(pts)
    if horizon is not None and n != horizon:
        raise ChunkRejected(
            'points', f'chunk has {n} points, the policy node announced h = {horizon}'
        )
    if not 1 <= n <= max_points:
        raise ChunkRejected('points', f'chunk has {n} points (accepted: 1..{max_points})')
    out = []
    for j, pt in enumerate(pts):
        a = np.asarray(pt.positions, dtype=np.float64)
        try:
            out.append(sim.validate_action(a))
        except ActionRejected as e:
            kind = (
                'wrong_size'
                if a.size != sim.action_dim
                else 'non_finite'
                if not np.isfinite(a).all()
                else 'out_of_range'
            )
            raise ChunkRejected(kind, f'point {j}: {e}') from None
    return out
