"""Is a bag one rollout?  Checks for mixed sources and for stamps that break the contract.

Two policy nodes on the same topics answer one observation with two different chunks; two
bridges publish observations, steps and episode summaries with colliding stamps and episode
numbers.  A bag that mixes them is not one rollout: its episode table, latencies and action
statistics would blend two runs.  :class:`SourceCheck` sees this from the bag alone:

* an observation stamp seen twice with different content (two bridges), or a chunk stamp seen
  twice (two policy nodes answering the same observation: with different points, or with the
  same points when both have the same seed -- one node publishes one chunk per observation);
* a bridge's own ``/diagnostics`` status saying ``source_problem`` (it saw a second answer, a
  second publisher or another bridge on its topics);
* a ``/sim/step`` (episode, step) seen twice, or two different ``/sim/episode`` summaries of one
  episode (two bridges: their episode numbers collide);
* a ``/diagnostics`` status name reported by two ``hardware_id`` (node names), or whose model
  identity (seed, checkpoint, weights, ...) alternates A, B, A (two nodes of one name: a
  restart or a live parameter change goes A, B and stays).  The policy node's
  ``policy_generation`` is part of the identity: a hot swap back to an earlier checkpoint
  (generations 1, 2, 3) goes A, B, A' and is one node.

Apart from that, the README asks for unique observation stamps: zero stamps (an unfilled
header) and repeated ones are counted and warned about.

Memory: one small integer pair per observation, chunk and step of the bag.
"""

from __future__ import annotations

import zlib
from typing import Any

BRIDGE_STATUS = "sim_bridge_node"  # sim_bridge.bridge.bridge_node.STATUS_NAME

# the identity keys of the policy node's and the bridge's status (laser_ros.policy_node,
# sim_bridge.bridge.bridge_node)
_IDENTITY_KEYS = (
    "checkpoint",
    "weights_sha256",
    "sha256",
    "agent",
    "variant",
    "env",
    "seed",
    "bridge_id",
    "deterministic",
    "step",
    "mode",
    "policy_generation",
)


class SourceCheck:
    """Fed by the analysis handlers; :meth:`mixed` and :meth:`stamp_warnings` say what it saw."""

    def __init__(self):
        self._obs: dict[int, int] = {}  # stamp -> CRC of the message
        self._chunks: dict[int, int] = {}
        self._steps: set[tuple[int, int]] = set()
        self._summaries: dict[int, int] = {}
        self._identity: dict[str, list[tuple]] = {}  # status name -> distinct identities, in order
        self._hw: dict[str, set[str]] = {}
        self.obs_zero = 0
        self.obs_backwards = 0  # a stamp earlier than the observation recorded before it
        self._last_obs_stamp: int | None = None
        self.obs_repeated = 0  # same stamp, same content
        self.obs_conflicting = 0  # same stamp, other content
        self.chunks_repeated = 0
        self.chunks_conflicting = 0
        self.steps_repeated = 0
        self.summaries_conflicting = 0
        self.identity_interleaved: set[str] = set()
        self.bridge_problems: dict[str, str] = {}  # bridge_id -> the last source_problem it said

    def observation(self, stamp: int, payload) -> None:
        if stamp == 0:
            self.obs_zero += 1
        elif self._last_obs_stamp is not None and stamp < self._last_obs_stamp:
            self.obs_backwards += 1
        if stamp:
            self._last_obs_stamp = stamp
        kind = _again(self._obs, stamp, payload)
        self.obs_repeated += kind == 1
        self.obs_conflicting += kind == 2

    def chunk(self, stamp: int, payload) -> None:
        kind = _again(self._chunks, stamp, payload)
        self.chunks_repeated += kind == 1
        self.chunks_conflicting += kind == 2

    def step(self, episode: int, step: int | None) -> None:
        if step is None:
            return
        key = (episode, step)
        if key in self._steps:
            self.steps_repeated += 1
        else:
            self._steps.add(key)

    def summary(self, episode: int, payload) -> None:
        self.summaries_conflicting += _again(self._summaries, episode, payload) == 2

    def status(self, name: str, hardware_id: str, values: dict[str, str]) -> None:
        if hardware_id:
            self._hw.setdefault(name, set()).add(hardware_id)
        if name == BRIDGE_STATUS and values.get("source_problem"):
            self.bridge_problems[values.get("bridge_id", "")] = values["source_problem"]
        ident = tuple((k, values[k]) for k in _IDENTITY_KEYS if k in values)
        if not ident:
            return
        seq = self._identity.setdefault(name, [])
        if seq and seq[-1] == ident:
            return
        if ident in seq:  # back to an identity seen before another: two nodes interleave
            self.identity_interleaved.add(name)
        seq.append(ident)

    def mixed(self) -> list[str]:
        """One line per sign that the bag mixes two sources (empty: one rollout)."""
        out = []
        if self.obs_conflicting:
            out.append(
                f"{self.obs_conflicting} /laser/observation stamp(s) carry two different "
                "observations: two bridges (or robots) publish on the same topic"
            )
        if self.chunks_conflicting:
            out.append(
                f"{self.chunks_conflicting} /laser/action_chunk stamp(s) carry two "
                "different chunks: two policy nodes answer the same observations"
            )
        if self.chunks_repeated:
            out.append(
                f"{self.chunks_repeated} observation(s) answered twice with the same chunk: two "
                "policy nodes (of the same seed) answer the same observations"
            )
        if self.steps_repeated:
            out.append(
                f"{self.steps_repeated} /sim/step (episode, step) pair(s) occur twice: two "
                "bridges' episodes are interleaved under the same numbers"
            )
        if self.summaries_conflicting:
            out.append(
                f"{self.summaries_conflicting} episode(s) have two different /sim/episode "
                "summaries: two bridges"
            )
        for name, hws in sorted(self._hw.items()):
            if len(hws) > 1:
                out.append(
                    f"/diagnostics status {name!r} comes from {len(hws)} nodes "
                    f"({', '.join(sorted(hws))})"
                )
        for bridge, problem in sorted(self.bridge_problems.items()):
            out.append(f"the bridge {bridge or '?'} reported mixed sources: {problem}")
        for name in sorted(
            self.identity_interleaved - {n for n, h in self._hw.items() if len(h) > 1}
        ):
            out.append(
                f"/diagnostics status {name!r} alternates between model identities "
                f"({_differing(self._identity[name])}): two nodes of one name"
            )
        return out

    def stamp_warnings(self) -> list[str]:
        out = []
        if self.obs_zero:
            out.append(
                f"{self.obs_zero} observation(s) stamped 0 (header not filled?): stamps "
                "must be unique per observation, the chunk that answers one names it"
            )
        if self.obs_backwards:
            out.append(
                f"{self.obs_backwards} observation stamp(s) earlier than the observation before "
                "(out of order): a sender's clock went back, or stamps are not its time"
            )
        if self.obs_repeated:
            out.append(
                f"{self.obs_repeated} observation stamp(s) repeated (same content): stamps "
                "must be unique per observation"
            )
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "observation_stamps": {
                "zero": self.obs_zero,
                "repeated": self.obs_repeated,
                "conflicting": self.obs_conflicting,
                "backwards": self.obs_backwards,
            },
            "action_chunk_stamps": {
                "repeated": self.chunks_repeated,
                "conflicting": self.chunks_conflicting,
            },
            "steps_repeated": self.steps_repeated,
            "summaries_conflicting": self.summaries_conflicting,
        }


def _again(table: dict[int, int], key: int, payload) -> int:
    """0: ``key`` is new; 1: seen with the same payload; 2: seen with another payload."""
    crc = zlib.crc32(payload)
    old = table.get(key)
    if old is None:
        table[key] = crc
        return 0
    return 1 if old == crc else 2


def _differing(idents: list[tuple]) -> str:
    keys = {k for ident in idents for k, _v in ident}
    vary = sorted(k for k in keys if len({dict(i).get(k) for i in idents}) > 1)
    return (
        ", ".join(f"{k}: {' / '.join(sorted({str(dict(i).get(k)) for i in idents}))}" for k in vary)
        or "?"
    )
