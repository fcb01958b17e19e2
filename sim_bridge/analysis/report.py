"""Rendering of analysis reports: terminal text, JSON document, CSV files."""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Iterable

from .core import SCHEMA_VERSION, compare
from .policies import policy_lines

EPISODE_COLUMNS = [
    "bag",
    "episode",
    "env",
    "task",
    "seed",
    "length",
    "return",
    "success",
    "time_to_success",
    "rejected_actions",
    "timeouts",
    "start_stamp_ns",
    "end_stamp_ns",
    "source",
    "recomputed_length",
    "recomputed_return",
    "recomputed_success",
    "recomputed_time_to_success",
    "agrees_with_steps",
]


def clean(obj: Any) -> Any:
    """NaN/inf -> None, numpy scalars -> Python (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [clean(v) for v in obj]
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        try:
            return clean(obj.item())
        except (TypeError, ValueError):
            return str(obj)
    return obj


def document(reports: list[dict[str, Any]], warnings: list[str] | None = None) -> dict[str, Any]:
    """The ``--json`` document."""
    return clean(
        {
            "schema": SCHEMA_VERSION,
            "bags": reports,
            "comparison": compare(reports),
            "warnings": list(warnings or [])
            + [f"{r['label']}: {w}" for r in reports for w in r["warnings"]],
        }
    )


def to_json(reports: list[dict[str, Any]], warnings: list[str] | None = None) -> str:
    return json.dumps(document(reports, warnings), indent=2, allow_nan=False)


# --------------------------------------------------------------------------- text
def _f(x, fmt="{:.3f}", none="-") -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return none
    return fmt.format(x)


def _pct(x) -> str:
    return _f(x, "{:.1%}")


def _table(rows: list[list[str]], header: list[str], right: Iterable[int] = ()) -> list[str]:
    right = set(right)
    w = [max(len(str(r[i])) for r in [header] + rows) for i in range(len(header))]

    def line(r):
        return "  ".join(
            str(c).rjust(w[i]) if i in right else str(c).ljust(w[i]) for i, c in enumerate(r)
        ).rstrip()

    return [line(header), line(["-" * x for x in w])] + [line(r) for r in rows]


def _header_lines(r: dict[str, Any]) -> list[str]:
    """The bag, its message count and state (complete, truncated, damaged)."""
    L: list[str] = []
    state = (
        "complete"
        if r["complete"]
        else (f"TRUNCATED, read up to the last complete chunk ({r['recovered_messages']} messages)")
    )
    dmg = r.get("damaged_chunks") or []
    if dmg:
        state += (
            "; DAMAGED: skipped "
            + ", ".join(
                f"{d['file']} chunk {', '.join(map(str, d['chunks'])) or '?'} ({d['error']})"
                for d in dmg
            )
            + "; every intact chunk read"
        )
    L.append(f"== {r['label']}  ({r['bag']})")
    L.append(f"   {sum(r['messages_by_topic'].values())} messages, {state}")
    L.append("")
    return L


def _episode_lines(r: dict[str, Any]) -> list[str]:
    """The episode table, success rate (Wilson CI), return, time to success."""
    L: list[str] = []
    rows = []
    for e in r["episodes"]:
        rows.append(
            [
                str(e["episode"]),
                str(e.get("task") or "-"),
                _f(e.get("seed"), "{}"),
                _f(e.get("length"), "{}"),
                _f(e.get("return"), "{:.3f}"),
                "yes" if e.get("success") else "no",
                _f(e.get("time_to_success"), "{:g}"),
                _f(e.get("rejected_actions"), "{}"),
                _f(e.get("timeouts"), "{}"),
                {True: "ok", False: "DIFFERS", None: "-"}[e.get("agrees_with_steps")],
            ]
        )
    L.append("episodes")
    if rows:
        L += [
            "  " + x
            for x in _table(
                rows,
                [
                    "ep",
                    "task",
                    "seed",
                    "length",
                    "return",
                    "success",
                    "t_success",
                    "rejected",
                    "timeouts",
                    "vs /sim/step",
                ],
                right=(0, 2, 3, 4, 6, 7, 8),
            )
        ]
    else:
        L.append("  (no finished episodes)")
    if r["incomplete_episodes"]:
        L.append(
            "  unfinished (not counted): "
            + ", ".join(
                f"ep {e['episode']} ({e['length']} steps)" for e in r["incomplete_episodes"]
            )
        )
    s = r["success"]
    L.append("")
    if s["episodes"]:
        L.append(
            f"success rate   {s['successes']}/{s['episodes']} = {_pct(s['rate'])}"
            f"  (95% Wilson CI {_pct(s['ci95'][0])} .. {_pct(s['ci95'][1])})"
        )
        if len(s["by_task"]) > 1:
            for t, d in s["by_task"].items():
                L.append(
                    f"  {t:<14} {d['successes']}/{d['episodes']} = {_pct(d['rate'])}"
                    f"  [{_pct(d['ci95'][0])} .. {_pct(d['ci95'][1])}]"
                )
    else:
        L.append("success rate   - (no finished episodes)")
    ret = r["returns"]
    L.append(
        f"return         mean {_f(ret['mean'])}  std {_f(ret['std'])}  "
        f"min {_f(ret['min'])}  max {_f(ret['max'])}"
    )
    tts = r["time_to_success"]
    if tts["count"]:
        L.append(
            f"time to succ.  mean {_f(tts['mean'], '{:.1f}')}  p50 {_f(tts['p50'], '{:.1f}')}"
            f"  max {_f(tts['max'], '{:g}')} steps"
        )
    return L


def _latency_lines(r: dict[str, Any]) -> list[str]:
    """Observation -> chunk latency and the latencies the nodes reported."""
    L: list[str] = []
    lat = r["latency"]
    d = lat["observation_to_action_ms"]
    L.append("")
    L.append("policy latency (observation receive -> action chunk receive, recorder clock)")
    if d["count"]:
        L.append(
            f"  n {d['count']}  mean {_f(d['mean'], '{:.2f}')}  std {_f(d['std'], '{:.2f}')}"
            f"  min {_f(d['min'], '{:.2f}')}  p50 {_f(d['p50'], '{:.2f}')}"
            f"  p90 {_f(d['p90'], '{:.2f}')}  p95 {_f(d['p95'], '{:.2f}')}"
            f"  p99 {_f(d['p99'], '{:.2f}')}  max {_f(d['max'], '{:.2f}')} ms"
        )
    else:
        L.append("  - (no observation/action pairs)")
    L.append(
        f"  observations {lat['observations']}, action chunks {lat['action_chunks']}, "
        f"unanswered observations {lat['unanswered_observations']}, "
        f"chunks without observation {lat['unmatched_action_chunks']}"
    )
    for k, v in lat["policy_reported"].items():
        L.append(
            f"  reported {k}: last {_f(v['last'], '{:.3g}')} (mean {_f(v['mean'], '{:.3g}')},"
            f" min {_f(v['min'], '{:.3g}')}, max {_f(v['max'], '{:.3g}')}, {v['count']} reports)"
        )
    return L


def _action_lines(r: dict[str, Any]) -> list[str]:
    """Action statistics per dimension, chunk usage, the applied actions."""
    L: list[str] = []
    a = r["actions"]
    L.append("")
    hz = a["horizon"]
    L.append(
        f"actions        {a['chunks']} chunks, {a['actions']} actions, dim {a['action_dim']},"
        f" horizon {hz['mode']}"
        + (f" (min {hz['min']}, max {hz['max']})" if hz["min"] != hz["max"] else "")
    )
    if a["per_dim"]:
        rows = [
            [
                p["name"],
                _f(p["mean"], "{:+.3f}"),
                _f(p["std"], "{:.3f}"),
                _f(p["min"], "{:+.3f}"),
                _f(p["max"], "{:+.3f}"),
                _pct(p["saturation_frac"]),
                _pct(p["saturated_low_frac"]),
                _pct(p["saturated_high_frac"]),
            ]
            for p in a["per_dim"]
        ]
        L += [
            "  " + x
            for x in _table(
                rows,
                ["dim", "mean", "std", "min", "max", "sat", "at -1", "at +1"],
                right=range(1, 8),
            )
        ]
    if a["non_finite"] or a["out_of_range"] or a["malformed_chunks"]:
        L.append(
            f"  non-finite {a['non_finite']}, outside [-1,1] {a['out_of_range']}, "
            f"malformed chunks {a['malformed_chunks']}"
        )
    u = r["chunk_usage"]
    if u["chunks"]:
        hist = "  ".join(f"{k}:{v}" for k, v in u["histogram"].items())
        L.append(
            f"chunk usage    mean {_f(u['mean_actions_used'], '{:.2f}')} actions applied per "
            f"chunk ({_pct(u['mean_fraction_used'])} of its length); used:chunks {hist}"
        )
        L.append(
            f"               unused chunks {u['chunks_unused']}, policy steps "
            f"{u['policy_steps']}, timeout_hold steps {u['timeout_hold_steps']}"
        )
    ap = r.get("applied_actions") or {}
    if ap.get("steps"):
        L.append(
            f"applied        {ap['steps']} actions recorded in /sim/step, max |a| "
            f"{_f(ap['max_abs'], '{:.3f}')}, bad {ap['bad']}; equal to their chunk's point "
            f"{ap['equal_to_chunk']}, different {ap['differs_from_chunk']}, chunk not in the bag "
            f"{ap['chunk_not_in_bag']}"
        )
    return L


def _rejection_lines(r: dict[str, Any]) -> list[str]:
    """Rejections, the model identity, camera frames, missing topics."""
    L: list[str] = []
    rj = r["rejections"]
    L.append("")
    L.append(
        f"rejected/dropped  episodes: rejected_actions {rj['episode_rejected_actions']}, "
        f"timeouts {rj['episode_timeouts']}"
    )
    for name, c in rj["diagnostics_counters"].items():
        reasons = rj["diagnostics_reasons"].get(name, {})
        txt = ", ".join(f"{k} {v:g}" for k, v in c.items())
        if reasons:
            txt += "; " + ", ".join(f"{k}: {v!r}" for k, v in reasons.items())
        L.append(f"  /diagnostics {name}: {txt}")
    for name, n in rj["diagnostics_error_reports"].items():
        L.append(f"  /diagnostics {name}: {n} ERROR-level reports")
    pol = r["diagnostics"].get("laser_policy_node", {}).get("last_values", {})
    ident = {
        k: v
        for k, v in pol.items()
        if k in ("checkpoint", "checkpoint_path", "sha256", "agent", "env", "step")
    }
    if ident:
        L.append("model          " + "  ".join(f"{k}={v}" for k, v in ident.items()))
    L.append("")
    frames = r.get("camera", {}).get("frames", 0)
    if frames:
        L.append(f"camera         {frames} frames (laser-analyze --video DIR: one MP4 per episode)")
    L.append(
        "topics         missing: "
        + (", ".join(r["topics_missing"]) or "none")
        + "; ignored: "
        + (", ".join(r["topics_ignored"]) or "none")
    )
    return L


def text_report(r: dict[str, Any]) -> str:
    """The text report of one bag (laser-analyze without --json)."""
    L = [
        *_header_lines(r),
        *_episode_lines(r),
        *policy_lines(r.get("policies") or {}),
        *_latency_lines(r),
        *_action_lines(r),
        *_rejection_lines(r),
    ]
    return "\n".join(L)


def comparison_text(reports: list[dict[str, Any]]) -> str:
    rows = []
    for c in compare(reports):
        rows.append(
            [
                c["label"],
                str(c["episodes"]),
                f"{_pct(c['success_rate'])} [{_pct(c['ci95_low'])}..{_pct(c['ci95_high'])}]",
                _f(c["mean_return"]),
                _f(c["mean_length"], "{:.1f}"),
                _f(c["latency_p50_ms"], "{:.2f}"),
                _f(c["latency_p95_ms"], "{:.2f}"),
                _f(c["mean_actions_used"], "{:.2f}"),
                _pct(c["saturation_frac"]),
                str(c["rejected_actions"]),
                str(c["timeouts"]),
            ]
        )
    return "\n".join(
        ["== comparison"]
        + [
            "  " + x
            for x in _table(
                rows,
                [
                    "bag",
                    "episodes",
                    "success [95% CI]",
                    "return",
                    "length",
                    "lat p50",
                    "lat p95",
                    "used/chunk",
                    "sat",
                    "rejected",
                    "timeouts",
                ],
                right=(1, 3, 4, 5, 6, 7, 8, 9, 10),
            )
        ]
    )


# --------------------------------------------------------------------------- CSV
def episode_rows(reports: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    for r in reports:
        for e in r["episodes"]:
            rc = e.get("recomputed") or {}
            row = {k: e.get(k) for k in EPISODE_COLUMNS}
            row["bag"] = r["label"]
            row["recomputed_length"] = rc.get("length")
            row["recomputed_return"] = rc.get("return")
            row["recomputed_success"] = rc.get("success")
            row["recomputed_time_to_success"] = rc.get("time_to_success")
            out.append(row)
    return out


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, bool):
        return int(v)
    return v


def _write_csv(path: Path, columns: list[str], rows: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for row in rows:
            w.writerow({k: _csv_value(row.get(k)) for k in columns})


def write_csv(
    target: str | Path,
    reports: list[dict[str, Any]],
    latency_samples: dict[str, list[tuple[int, float]]] | None = None,
) -> list[Path]:
    """``target`` ending in ``.csv``: the episode table of all bags in that file.  Otherwise a
    directory with ``episodes.csv``, ``summary.csv`` (one row per bag), ``actions.csv`` (one
    row per bag and action dimension) and ``latency.csv`` (one row per matched chunk)."""
    target = Path(target)
    if target.suffix.lower() == ".csv" and not target.is_dir():
        target.parent.mkdir(parents=True, exist_ok=True)
        _write_csv(target, EPISODE_COLUMNS, episode_rows(reports))
        return [target]
    target.mkdir(parents=True, exist_ok=True)
    files = []
    p = target / "episodes.csv"
    _write_csv(p, EPISODE_COLUMNS, episode_rows(reports))
    files.append(p)
    comp = compare(reports)
    p = target / "summary.csv"
    _write_csv(p, list(comp[0].keys()) if comp else ["label"], comp)
    files.append(p)
    rows = []
    for r in reports:
        for d in r["actions"]["per_dim"]:
            rows.append({"bag": r["label"], **d})
    p = target / "actions.csv"
    _write_csv(
        p,
        [
            "bag",
            "dim",
            "name",
            "count",
            "mean",
            "std",
            "min",
            "max",
            "saturation_frac",
            "saturated_low_frac",
            "saturated_high_frac",
        ],
        rows,
    )
    files.append(p)
    if latency_samples is not None:
        rows = [
            {"bag": lab, "obs_stamp_ns": s, "latency_ms": v}
            for lab, samples in latency_samples.items()
            for s, v in samples
        ]
        p = target / "latency.csv"
        _write_csv(p, ["bag", "obs_stamp_ns", "latency_ms"], rows)
        files.append(p)
    return files


def csv_text(reports: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=EPISODE_COLUMNS)
    w.writeheader()
    for row in episode_rows(reports):
        w.writerow({k: _csv_value(row.get(k)) for k in EPISODE_COLUMNS})
    return buf.getvalue()
