"""Which policy answered which episode: the policy node's identity over a bag.

The policy node's /diagnostics status carries the identity of the policy serving now
(``checkpoint``, ``weights_sha256``, ...), ``policy_generation`` (1 at the first load, +1 per
hot swap or reconfigure) and ``policy_since_stamp_ns``: the stamp of the first observation that
policy answered.  The chunks carry no identity (their header is the observation's), so the chunk
answering the observation of stamp ``t`` came from the policy with the latest since-stamp
``<= t``.  :class:`PolicyTrack` collects the distinct policies (one per generation and node; a
restart starts again at generation 1, with another since-stamp) and, per episode, the stamps of
the observations its policy steps applied; :meth:`PolicyTrack.report` credits each to a policy.

Memory: one integer per answered observation that a ``/sim/step`` applied.
"""

from __future__ import annotations

import bisect
import string
from array import array
from typing import Any


def _int(text: str | None) -> int | None:
    try:
        return int(str(text))
    except (TypeError, ValueError):
        return None


class PolicyTrack:
    """Fed with the /diagnostics statuses and the policy steps of /sim/step."""

    def __init__(self):
        self._policies: list[dict[str, Any]] = []  # in order of first report
        self._episode_stamps: dict[int, array] = {}  # episode -> observation stamps applied

    def status(self, hardware_id: str, values: dict[str, str]) -> None:
        """One /diagnostics status; only one with a ``policy_generation`` is a policy's."""
        gen = _int(values.get("policy_generation"))
        if gen is None or gen < 1 or values.get("lifecycle_state") == "unconfigured":
            return  # not a policy node's, or none loaded (its since-stamp is the old policy's)
        since = _int(values.get("policy_since_stamp_ns"))
        ident = {
            "node": hardware_id,
            "generation": gen,
            "checkpoint": values.get("checkpoint", ""),
            "weights_sha256": values.get("weights_sha256", values.get("sha256", "")),
        }
        for p in reversed(self._policies):
            if all(p[k] == v for k, v in ident.items()) and (
                since is None or p["since_stamp_ns"] in (None, since)
            ):
                if p["since_stamp_ns"] is None:
                    p["since_stamp_ns"] = since
                _add_seed(p, values)
                return
        p = {**ident, "since_stamp_ns": since, "seeds": []}
        _add_seed(p, values)
        self._policies.append(p)

    def policy_step(self, episode: int, obs_stamp: int) -> None:
        """A /sim/step that applied the chunk answering the observation of ``obs_stamp``."""
        stamps = self._episode_stamps.get(episode)
        if stamps is None:
            stamps = self._episode_stamps[episode] = array("q")
        if not stamps or stamps[-1] != obs_stamp:
            stamps.append(obs_stamp)

    def report(self, warnings: list[str]) -> dict[str, Any]:
        """The policies seen, per episode the policies that answered it and the switches."""
        if not self._policies:
            return {"policies": [], "episodes": [], "switches": [], "unattributed": 0}
        known = sorted(
            (p for p in self._policies if p["since_stamp_ns"] is not None),
            key=lambda p: p["since_stamp_ns"],
        )
        ordered = known + [p for p in self._policies if p["since_stamp_ns"] is None]
        for i, p in enumerate(ordered):
            p["label"] = _label(i)
        since = [p["since_stamp_ns"] for p in known]
        episodes, unattributed = [], 0
        for ep in sorted(self._episode_stamps):
            counts: dict[str, int] = {}
            for t in self._episode_stamps[ep]:
                i = bisect.bisect_right(since, t) - 1
                if i < 0:
                    unattributed += 1
                    continue
                counts[known[i]["label"]] = counts.get(known[i]["label"], 0) + 1
            episodes.append(
                {
                    "episode": ep,
                    "policies": sorted(counts),
                    "observations": dict(sorted(counts.items())),
                    "switch": len(counts) > 1,
                }
            )
        _warn(warnings, ordered, unattributed)
        return {
            "policies": ordered,
            "episodes": episodes,
            "switches": _switches(known, episodes, self._episode_stamps),
            "unattributed": unattributed,
        }


def _add_seed(p: dict[str, Any], values: dict[str, str]) -> None:
    seed = values.get("seed")
    if seed is not None and seed not in p["seeds"]:
        p["seeds"].append(seed)


def _label(i: int) -> str:
    letters = string.ascii_uppercase
    return letters[i] if i < len(letters) else f"P{i + 1}"


def _switches(
    known: list[dict[str, Any]], episodes: list[dict[str, Any]], stamps: dict[int, array]
) -> list[dict[str, Any]]:
    """Each change of policy: from, to, its since-stamp and the episode whose observations it
    answered first (``mid_episode``: that episode had been answered by the old one before)."""
    out = []
    for old, new in zip(known, known[1:]):
        s = new["since_stamp_ns"]
        first = next(
            (e for e in episodes if any(t >= s for t in stamps[e["episode"]])),
            None,
        )
        mid = first is not None and any(t < s for t in stamps[first["episode"]])
        out.append(
            {
                "from": old["label"],
                "to": new["label"],
                "since_stamp_ns": s,
                "episode": None if first is None else first["episode"],
                "mid_episode": mid,
            }
        )
    return out


def _warn(warnings: list[str], ordered: list[dict[str, Any]], unattributed: int) -> None:
    for p in ordered:
        if p["since_stamp_ns"] is None and p["generation"] > 1:
            warnings.append(
                f"policy {p['label']} (generation {p['generation']}, {p['checkpoint'] or '?'}) "
                "reported without policy_since_stamp_ns: it answered nothing before the bag "
                "ended, or its later status is not in the bag; observations it answered are "
                "credited to the policy before it"
            )
    if unattributed:
        warnings.append(
            f"{unattributed} applied chunk(s) answer observations stamped before every "
            "policy_since_stamp_ns in the bag: their policy is unknown"
        )


def policy_text(p: dict[str, Any]) -> str:
    """``policy A (generation 1, checkpoint runs/a, sha256 0123456789ab)``."""
    sha = str(p.get("weights_sha256") or "?")[:12]
    return (
        f"policy {p['label']} (generation {p['generation']}, checkpoint "
        f"{p.get('checkpoint') or '?'}, sha256 {sha})"
    )


def policy_lines(pol: dict[str, Any]) -> list[str]:
    """The text report's lines: runs of episodes per policy, each switch."""
    if not pol or not pol.get("policies"):
        return []
    by_label = {p["label"]: p for p in pol["policies"]}
    runs: list[tuple[list[int], list[str]]] = []  # (episodes, policies), consecutive equal
    for e in pol["episodes"]:
        if runs and runs[-1][1] == e["policies"] and not e["switch"]:
            runs[-1][0].append(e["episode"])
        else:
            runs.append(([e["episode"]], e["policies"]))
    parts = []
    for eps, labels in runs:
        what = f"episode {eps[0]}" if len(eps) == 1 else f"episodes {eps[0]}-{eps[-1]}"
        if not labels:
            parts.append(f"{what}: no attributed policy")
        elif len(labels) == 1:
            parts.append(f"{what}: {policy_text(by_label[labels[0]])}")
        else:
            parts.append(f"{what}: SWITCH {' -> '.join(labels)} within the episode")
    L = ["policies: " + "; ".join(parts)]
    for s in pol["switches"]:
        where = (
            "no applied observation after it"
            if s["episode"] is None
            else f"{'mid-' if s['mid_episode'] else 'from the start of '}episode {s['episode']}"
        )
        L.append(
            f"   switch {s['from']} -> {s['to']} at observation stamp {s['since_stamp_ns']} "
            f"({where}): {policy_text(by_label[s['to']])}"
        )
    unseen = [p for p in pol["policies"] if p["since_stamp_ns"] is None]
    for p in unseen:
        L.append(f"   {policy_text(p)}: reported, no observation answered in the bag")
    return L
