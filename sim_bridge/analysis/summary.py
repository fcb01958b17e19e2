"""The report of one bag (``laser-analyze``): what ``BagAnalyzer``'s streaming pass gathered,
turned into the plain, JSON-serialisable dict the CLI prints, tabulates and plots -- the episode
table checked against the bridge's own summaries, success with its Wilson interval, latency,
action and chunk-usage statistics, the applied actions' check, rejections, diagnostics, topic
warnings and the chosen episode's traces. Functions of the analyzer's state (``an``), so the
pass (``core.py``) and the report can be read apart.
"""

from __future__ import annotations

import math
from collections import Counter
from typing import Any

import numpy as np

from laser_ros.topics import CAMERA, OPTIONAL_TOPICS, TOPIC_TYPES

from .stats import summarize, wilson_interval

_SAT_EPS = 1e-9  # an action this close to +-1 counts as saturated

# docs/topics.md
CONTRACT_TOPICS = dict(TOPIC_TYPES)


# what each missing topic costs the analysis
_MISSING_EFFECT = {
    "/laser/observation": "no policy latency",
    "/laser/action_chunk": "no policy latency, no action statistics, no action traces",
    "/sim/step": "no cross-check of episode summaries, no chunk usage",
    "/sim/effector": "no effector trajectory",
    "/sim/episode": "no episode table from the bridge (recomputed from /sim/step instead)",
    "/clock": "nothing lost",
    "/diagnostics": "no rejected/dropped counters, no policy-reported latency",
    CAMERA: "no video (record with laser-rollout --camera)",
}


PENDING_MAX = 4096


_COUNTER_WORDS = (
    "reject",
    "drop",
    "invalid",
    "timeout",
    "error",
    "skip",
    "late",
    "nan",
    "stale",
    "duplicate",
)


def number(v: Any, default: Any = None, *, as_int: bool = False) -> Any:
    """A value of a DiagnosticArray status (a decimal string) as a float, or with ``as_int`` as
    an int through float ("3.0" -> 3); ``default`` when it is missing or not a number."""
    try:
        x = float(v)
        return int(x) if as_int else x
    except (TypeError, ValueError):
        return default


def _success_stats(episodes: list[dict]) -> dict[str, Any]:
    """Success rate with its Wilson 95% interval, overall and per task."""
    succ_n = sum(1 for e in episodes if e["success"])
    lo, hi = wilson_interval(succ_n, len(episodes))
    by_task: dict[str, dict[str, Any]] = {}
    for e in episodes:
        d = by_task.setdefault(str(e["task"]), {"episodes": 0, "successes": 0})
        d["episodes"] += 1
        d["successes"] += int(bool(e["success"]))
    for d in by_task.values():
        d["rate"] = d["successes"] / d["episodes"]
        d["ci95"] = list(wilson_interval(d["successes"], d["episodes"]))
    return {
        "episodes": len(episodes),
        "successes": succ_n,
        "rate": (succ_n / len(episodes)) if episodes else None,
        "ci95": [lo, hi],
        "ci_method": "wilson",
        "by_task": dict(sorted(by_task.items())),
    }


def _row_from_steps(ep: int, st: list) -> dict[str, Any]:
    """Episode ``ep``'s table row recomputed from its /sim/step records ``st`` alone."""
    return {
        "episode": ep,
        "env": "",
        "task": "",
        "seed": None,
        "length": st[0],
        "return": st[1],
        "success": 1 if st[2] is not None else 0,
        "time_to_success": float(st[2]) if st[2] is not None else float("nan"),
        "start_stamp_ns": st[6],
        "end_stamp_ns": st[7],
        "rejected_actions": None,
        "timeouts": st[5],
        "recomputed": None,
        "agrees_with_steps": None,
        "source": "steps",
    }


# a chunk recorded this much before the observation it answers is not recorder jitter
ANSWER_BEFORE_QUESTION_NS = 50_000_000


_LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}


def check_applied(
    an: Any, text: str | None, obs_stamp: int | None, chunk_index: str | None
) -> None:
    """Check one applied action (``/sim/step``'s ``action``): finite, in [-1, 1], and for a
    policy step (``obs_stamp`` given) equal in float32 to the point of the chunk it names."""
    if text is None:  # a bag from a bridge before the key existed
        an.applied_without += 1
        return
    an.applied_n += 1
    try:
        a = [float(x) for x in text.split(",")]
    except ValueError:  # unparsable or empty: not a valid command
        an.applied_bad_values += 1
        return
    mags = [abs(v) for v in a]
    if not all(v <= 1.0 for v in mags):  # `not <=`: NaN anywhere counts too (max() would skip it)
        an.applied_bad_values += 1
        return
    if max(mags) > an.applied_max_abs:
        an.applied_max_abs = max(mags)
    if obs_stamp is None:
        return
    points = an._chunk_f32.get(obs_stamp)
    j = number(chunk_index, -1, as_int=True)
    if points is not None:
        compare_applied(an, points, j, a)
        return
    w = an._applied_waiting  # the chunk may still come: compared when it does
    w.setdefault(obs_stamp, []).append((j, a))
    if len(w) > PENDING_MAX:
        for k in list(w)[: PENDING_MAX // 2]:
            an.applied_unverified += len(w.pop(k))


def compare_applied(an: Any, points: list[list[float]], j: int, a: list[float]) -> None:
    if not 0 <= j < len(points):
        an.applied_unverified += 1
    elif points[j] == a:
        an.applied_equal += 1
    else:
        an.applied_differs += 1


def applied_stats(an: Any) -> dict[str, Any]:
    # steps whose chunk never came: not in the bag
    an.applied_unverified += sum(len(v) for v in an._applied_waiting.values())
    an._applied_waiting.clear()
    if an.applied_bad_values:
        an.warnings.append(
            f"{an.applied_bad_values} applied action(s) in /sim/step are not finite, not in "
            "[-1, 1] or unreadable: the simulation got a bad command"
        )
    if an.applied_differs:
        why = (
            "the bag mixes sources (MIXED SOURCES below): another source's chunk of that "
            "stamp was applied"
            if an.sources.mixed()
            else "the simulation got what the policy did not send"
        )
        an.warnings.append(
            f"{an.applied_differs} policy step(s) in /sim/step applied an action that "
            f"differs from the point of the chunk they name: {why}"
        )
    return {
        "steps": an.applied_n,
        "steps_without_action": an.applied_without,
        "bad": an.applied_bad_values,
        "max_abs": an.applied_max_abs if an.applied_n else None,
        "equal_to_chunk": an.applied_equal,
        "differs_from_chunk": an.applied_differs,
        "chunk_not_in_bag": an.applied_unverified,
    }


def finalize_usage(an: Any, n: int | None) -> None:
    u = an._usage
    keys = list(u) if n is None else list(u)[:n]
    ch = an._chunk_h
    for k in keys:
        used = u.pop(k)
        h = ch.pop(k, None)
        an.usage_hist[used] += 1
        if h:
            an.usage_frac_sum += used / h
            an.usage_frac_n += 1
        else:
            an.chunks_unknown_h += 1
        if k > an._last_final_stamp:
            an._last_final_stamp = k
    # chunks older than everything finalised and never used by a step: unused
    if ch:
        lim = an._last_final_stamp
        stale = [k for k in ch if k < lim and k not in u]
        if n is None:
            stale = [k for k in ch if k not in u]
        for k in stale:
            del ch[k]
            an.chunks_unused += 1
            an.usage_hist[0] += 1


def report(an: Any) -> dict[str, Any]:
    missing, ignored, mixed = topic_warnings(an)
    decoded = sum(an.topic_counts.get(t, 0) - an.decode_errors.get(t, 0) for t in an.handled_topics)
    episodes, incomplete = episode_table(an)
    rets = [e["return"] for e in episodes]
    tts = [
        e["time_to_success"]
        for e in episodes
        if e["success"] and not math.isnan(e["time_to_success"])
    ]
    latency = latency_stats(an)
    actions = action_stats(an)
    usage = usage_stats(an)
    rejections = rejection_stats(an, episodes)
    sel = an.sel_episode
    report = {
        "bag": str(an.bag),
        "label": an.label,
        "files": [str(f) for f in an.files],
        "complete": all(s.complete for s in an.scans),
        "truncated": any(s.truncated for s in an.scans),
        "damaged_chunks": [d.to_dict() for s in an.scans for d in s.damaged],
        "recovered_messages": sum(s.messages for s in an.scans),
        "bytes": {
            "total": sum(s.bytes_total for s in an.scans),
            "read": sum(s.bytes_ok for s in an.scans),
        },
        "metadata_yaml": an.meta is not None,
        "decoded_messages": decoded,
        "mixed_sources": mixed,
        "sources": an.sources.to_dict(),
        "messages_by_topic": dict(sorted(an.topic_counts.items())),
        "topics_missing": missing,
        "topics_ignored": ignored,
        "episodes": episodes,
        "incomplete_episodes": incomplete,
        "stale_summaries": list(an.stale_summaries),
        "success": _success_stats(episodes),
        "returns": summarize(rets),
        "time_to_success": summarize(tts),
        "latency": latency,
        "actions": actions,
        "chunk_usage": usage,
        "applied_actions": applied_stats(an),
        "rejections": rejections,
        "diagnostics": diagnostics_summary(an),
        "policies": an.policies.report(an.warnings),
        "effector": {
            "messages": an.n_effector,
            "episodes_with_effector": len(an.eff_by_episode),
        },
        "camera": {"frames": 0 if CAMERA in an.type_mismatch else an.topic_counts.get(CAMERA, 0)},
        "trace_episode": sel,
        "warnings": list(an.warnings),
    }
    return report


def topic_warnings(an: Any) -> tuple[list[str], list[str], list[str]]:
    """Warn of missing or mistyped contract topics, undecodable messages and mixed sources;
    returns (missing topics, ignored topics, mixed-source signs)."""
    W = an.warnings
    present = {t for t, n in an.topic_counts.items() if n > 0}
    # an optional topic (the camera) is missing only if it is there with the wrong type
    missing = [
        t
        for t in CONTRACT_TOPICS
        if t in an.type_mismatch or (t not in present and t not in OPTIONAL_TOPICS)
    ]
    for t in missing:
        why = (
            f" (type {an.type_mismatch[t]}, expected {CONTRACT_TOPICS[t]})"
            if t in an.type_mismatch
            else ""
        )
        W.append(f"topic {t} missing from the bag{why}: {_MISSING_EFFECT[t]}")
    ignored = sorted(t for t in an.topic_counts if t not in CONTRACT_TOPICS)
    for t, n in sorted(an.decode_errors.items()):
        W.append(f"{n} messages on {t} could not be decoded")
    mixed = an.sources.mixed()
    W += [f"MIXED SOURCES: {m}" for m in mixed]
    W += an.sources.stamp_warnings()
    if an.answered_before_asked:
        W.append(
            f"{an.answered_before_asked} action chunk(s) recorded more than "
            f"{ANSWER_BEFORE_QUESTION_NS // 10**6} ms before the observation whose stamp they "
            "carry (a negative latency): a stamp reused or set ahead by its sender"
        )
    return missing, ignored, mixed


def latency_stats(an: Any) -> dict[str, Any]:
    """Observation -> chunk latency from the bag's stamps, and what the nodes reported."""
    lat_ms = np.asarray(an.lat_ns, dtype=np.float64) / 1e6
    policy_reported: dict[str, Any] = {}
    for name, d in an.diag.items():
        for k, (n, s, mn, mx) in d["numeric"].items():
            policy_reported[f"{name}/{k}"] = {
                "count": n,
                "mean": s / n,
                "min": mn,
                "max": mx,
                "last": number(d["last"].get(k)),
            }
    return {
        "observation_to_action_ms": summarize(lat_ms.tolist()),
        "observations": an.n_obs,
        "action_chunks": an.n_chunks,
        "matched": int(lat_ms.size),
        "unanswered_observations": an.unanswered + len(an._pending_obs),
        "unmatched_action_chunks": an.unmatched_chunks + len(an._pending_chunks),
        "answered_before_asked": an.answered_before_asked,
        "policy_reported": policy_reported,
    }


def diagnostics_summary(an: Any) -> dict[str, Any]:
    """Per /diagnostics status name: reports, levels, the last message and values."""
    return {
        name: {
            "reports": d["reports"],
            "levels": {_LEVELS.get(k, str(k)): v for k, v in sorted(d["levels"].items())},
            "last_message": d["last_message"],
            "last_values": dict(d["last"]),
        }
        for name, d in sorted(an.diag.items())
    }


def episode_table(an: Any) -> tuple[list[dict], list[dict]]:
    """(episodes, incomplete): each /sim/episode summary checked against its /sim/step
    records, or without any summary the episodes /sim/step shows finished; and the episodes
    with /sim/step records but no summary (not counted)."""
    W = an.warnings
    episodes = summarised_episodes(an)
    incomplete = []
    no_summaries = not an.summaries
    for ep in sorted(an.steps):
        if ep in an.summaries:
            continue
        st = an.steps[ep]
        row = _row_from_steps(ep, st)
        if no_summaries and (st[3] or st[4]):
            episodes.append(row)  # finished (terminated/truncated) per /sim/step
        else:
            incomplete.append(row)
    if no_summaries and episodes:
        W.append(
            "no /sim/episode summaries: the episode table is recomputed from /sim/step "
            "(task and seed unknown)"
        )
    if incomplete:
        eps = ", ".join(str(e["episode"]) for e in incomplete)
        W.append(
            f"episode(s) {eps}: /sim/step messages but no /sim/episode summary "
            f"(bag ended mid-episode?); not counted in the success rate"
        )
    return episodes, incomplete


def summarised_episodes(an: Any) -> list[dict]:
    """One row per /sim/episode summary of this recording, checked against its /sim/step
    records where the bag has them; summaries replayed from before the recording are left
    out (``stale_summaries``)."""
    episodes = []
    have_steps = bool(an.steps)
    for ep in sorted(an.summaries):
        row = dict(an.summaries[ep])
        row["source"] = "summary"
        st = an.steps.get(ep)
        if st is not None:
            check_summary(an, ep, row, st)
        elif have_steps:
            # /sim/episode is transient-local: a recorder that joins late receives the
            # summaries of episodes run before it started.  Not part of this recording.
            an.stale_summaries.append(ep)
            continue
        else:
            row["recomputed"] = None
            row["agrees_with_steps"] = None
        episodes.append(row)
    if an.stale_summaries:
        an.warnings.append(
            f"/sim/episode summaries without any /sim/step in the bag (episodes "
            f"{', '.join(map(str, an.stale_summaries))}): transient-local replays from "
            f"before the recording started?  Not counted"
        )
    return episodes


def check_summary(an: Any, ep: int, row: dict, st: list) -> None:
    """Episode ``ep``'s summary ``row`` against what its /sim/step records ``st`` give: the
    recomputed values and whether they agree go into ``row``, a disagreement is warned."""
    rec = {
        "length": st[0],
        "return": st[1],
        "success": 1 if st[2] is not None else 0,
        "time_to_success": float(st[2]) if st[2] is not None else float("nan"),
        "timeout_hold_steps": st[5],
    }
    row["recomputed"] = rec
    diffs = []
    if row["length"] is not None and row["length"] != rec["length"]:
        diffs.append(f"length {row['length']} vs {rec['length']}")
    r0, r1 = row["return"], rec["return"]
    if not (
        math.isclose(r0, r1, rel_tol=1e-6, abs_tol=1e-6) or (math.isnan(r0) and math.isnan(r1))
    ):
        diffs.append(f"return {r0:.6g} vs {r1:.6g}")
    if int(bool(row["success"])) != rec["success"]:
        diffs.append(f"success {row['success']} vs {rec['success']}")
    t0, t1 = row["time_to_success"], rec["time_to_success"]
    if not ((math.isnan(t0) and math.isnan(t1)) or (t0 == t1)):
        diffs.append(f"time_to_success {t0:g} vs {t1:g}")
    row["agrees_with_steps"] = not diffs
    if diffs:
        an.warnings.append(
            f"episode {ep}: /sim/episode summary disagrees with /sim/step "
            f"(summary vs recomputed): {'; '.join(diffs)}"
        )


def action_stats(an: Any) -> dict[str, Any]:
    A = an.action_dim or 0
    per_dim = []
    if an._act_sum is not None:
        for i in range(A):
            n = an._act_cnt[i]
            mean = an._act_sum[i] / n if n else float("nan")
            var = max(0.0, an._act_sq[i] / n - mean * mean) if n else float("nan")
            per_dim.append(
                {
                    "dim": i,
                    "name": f"a{i}",
                    "count": int(n),
                    "mean": float(mean),
                    "std": float(math.sqrt(var)) if n else float("nan"),
                    "min": float(an._act_min[i]),
                    "max": float(an._act_max[i]),
                    "saturation_frac": float(an._act_sat[i] / n) if n else float("nan"),
                    "saturated_low_frac": float(an._act_sat_lo[i] / n) if n else float("nan"),
                    "saturated_high_frac": float(an._act_sat_hi[i] / n) if n else float("nan"),
                }
            )
    total = (
        float(an._act_sat.sum() / an._act_cnt.sum())
        if (an._act_sum is not None and an._act_cnt.sum())
        else None
    )
    hz = an.horizons
    return {
        "chunks": an.n_chunks,
        "actions": int(an._act_n),
        "action_dim": an.action_dim,
        "horizon": {
            "min": min(hz) if hz else None,
            "max": max(hz) if hz else None,
            "mode": hz.most_common(1)[0][0] if hz else None,
            "histogram": {str(k): v for k, v in sorted(hz.items())},
        },
        "per_dim": per_dim,
        "saturation_frac": total,
        "non_finite": an.act_nonfinite,
        "out_of_range": an.act_out_of_range,
        "malformed_chunks": an.malformed_chunks,
    }


def usage_stats(an: Any) -> dict[str, Any]:
    hist = an.usage_hist
    used_chunks = sum(v for k, v in hist.items() if k > 0)
    n_all = sum(hist.values())
    mean_used = (sum(k * v for k, v in hist.items()) / n_all) if n_all else None
    return {
        "chunks": n_all,
        "chunks_used": used_chunks,
        "chunks_unused": hist.get(0, 0),
        "mean_actions_used": mean_used,
        "mean_fraction_used": (an.usage_frac_sum / an.usage_frac_n) if an.usage_frac_n else None,
        "histogram": {str(k): v for k, v in sorted(hist.items())},
        "policy_steps": an.policy_steps,
        "timeout_hold_steps": an.hold_steps,
        "steps_referencing_unreceived_chunks": an.chunks_unknown_h,
    }


def rejection_stats(an: Any, episodes: list[dict]) -> dict[str, Any]:
    counters: dict[str, dict[str, float]] = {}
    reasons: dict[str, dict[str, str]] = {}
    for name, d in an.diag.items():
        for k, v in d["last"].items():
            kl = k.lower()
            if "latency" in kl:
                continue
            if any(w in kl for w in _COUNTER_WORDS):
                x = number(v)
                if x is not None:
                    counters.setdefault(name, {})[k] = x
                elif "reason" in kl or isinstance(v, str):
                    reasons.setdefault(name, {})[k] = v
    return {
        "episode_rejected_actions": int(sum(e.get("rejected_actions") or 0 for e in episodes)),
        "episode_timeouts": int(sum(e.get("timeouts") or 0 for e in episodes)),
        "diagnostics_counters": counters,  # last reported value (counters are cumulative)
        "diagnostics_reasons": reasons,
        "diagnostics_error_reports": {
            name: int(d["levels"].get(2, 0)) for name, d in an.diag.items() if d["levels"].get(2, 0)
        },
    }


def traces(an: Any) -> dict[str, Any]:
    """Applied actions and effector positions of :attr:`sel_episode`."""
    steps = an.sel_steps
    A = an.action_dim or 0
    acts = np.full((len(steps), A), np.nan)
    src = []
    chunk_start = []
    for i, (_n, obs_stamp, ci, s, _r, _t) in enumerate(steps):
        src.append(s)
        pts = an.sel_chunks.get(obs_stamp)
        if s == "policy" and pts is not None and 0 <= ci < len(pts) and len(pts[ci]) == A:
            acts[i] = pts[ci]
        if ci == 0 and s == "policy":
            chunk_start.append(i)
    eff = np.array([e[1:] for e in sorted(an.sel_effector)], dtype=np.float64).reshape(-1, 3)
    return {
        "episode": an.sel_episode,
        "actions": acts,
        "source": src,
        "chunk_starts": chunk_start,
        "effector": eff,
        "rewards": np.array([s[4] for s in steps]),
    }


def tally_status(
    diag: dict[str, dict[str, Any]], level: int, name: str, message: str, vals: dict[str, str]
) -> None:
    """Add one /diagnostics status to the per-name tally: reports, levels, the last values and
    message, and count/sum/min/max of every latency value."""
    d = diag.get(name)
    if d is None:
        d = diag[name] = {
            "reports": 0,
            "levels": Counter(),
            "last": {},
            "numeric": {},
            "last_message": "",
        }
    d["reports"] += 1
    d["levels"][level] += 1
    d["last"].update(vals)
    d["last_message"] = message
    for k, v in vals.items():
        if "latency" in k.lower():
            x = number(v)
            if x is None or math.isnan(x):
                continue
            agg = d["numeric"].get(k)
            if agg is None:
                agg = d["numeric"][k] = [0, 0.0, x, x]
            agg[0] += 1
            agg[1] += x
            agg[2] = min(agg[2], x)
            agg[3] = max(agg[3], x)


def flush_actions(an: Any) -> None:
    if not an._act_rows:
        return
    a = np.asarray(an._act_rows, dtype=np.float64)
    an._act_rows = []
    fin = np.isfinite(a)
    if not fin.all():
        an.act_nonfinite += int((~fin).sum())
        a = np.where(fin, a, np.nan)
    an.act_out_of_range += int(np.nansum(np.abs(a) > 1.0 + 1e-6))
    if an._act_sum is None:
        A = a.shape[1]
        an._act_sum = np.zeros(A)
        an._act_sq = np.zeros(A)
        an._act_min = np.full(A, np.inf)
        an._act_max = np.full(A, -np.inf)
        an._act_sat = np.zeros(A)
        an._act_sat_lo = np.zeros(A)
        an._act_sat_hi = np.zeros(A)
        an._act_cnt = np.zeros(A)
    valid = ~np.isnan(a)
    a0 = np.where(valid, a, 0.0)
    an._act_cnt += valid.sum(0)
    an._act_sum += a0.sum(0)
    an._act_sq += (a0 * a0).sum(0)
    an._act_min = np.fmin(an._act_min, np.nanmin(np.where(valid, a, np.inf), 0))
    an._act_max = np.fmax(an._act_max, np.nanmax(np.where(valid, a, -np.inf), 0))
    hi = a0 >= 1.0 - _SAT_EPS
    lo = a0 <= -1.0 + _SAT_EPS
    an._act_sat_hi += hi.sum(0)
    an._act_sat_lo += lo.sum(0)
    an._act_sat += (hi | lo).sum(0)
    an._act_n += a.shape[0]
