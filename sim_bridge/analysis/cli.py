"""``laser-analyze BAG [BAG ...] [--json] [--csv FILE_OR_DIR] [--plots DIR] [--video DIR]``

Per-episode table, success rate with a 95% Wilson interval, policy latency, action
statistics, chunk usage and rejected/dropped counters for each bag; with several bags also
a comparison table (and ``compare.png``).  Warnings (truncated bag, missing topics, episode
summaries that disagree with the per-step data, ...) go to stderr, and into the JSON.

BAG: a rosbag2 directory (ours or ``ros2 bag record -s mcap``; metadata.yaml optional) or a
``.mcap`` file.  Exit status: 0; 2 when a bag cannot be read at all, holds no rollout topics
(a foreign MCAP) or none of their messages decode (or, with ``--video``, has no camera frames,
or a video to write already exists); 3 when a bag mixes sources (two bridges or two policy
nodes on the same topics, see :mod:`sim_bridge.analysis.sources`): the report is printed, then
one error line per such bag.

``--video DIR``: one MP4 per episode (``DIR/episode_NNN.mp4``; several bags: ``DIR/<label>/``)
from the camera frames of a ``laser-rollout --camera`` bag, captioned with episode, step,
success and return so far (see :mod:`sim_bridge.analysis.video`).

``--json`` document (``schema: "laser-analyze/1"``)::

    schema, bags: [report, ...], comparison: [row per bag], warnings: ["label: ...", ...]

    report: bag, label, files, complete, truncated, recovered_messages, bytes{total, read},
      damaged_chunks[{file, chunks, offset, end, error, messages_lost}], metadata_yaml,
      decoded_messages, mixed_sources: [line, ...], sources{observation_stamps{zero, repeated,
      conflicting}, action_chunk_stamps{repeated, conflicting}, steps_repeated,
      summaries_conflicting}, messages_by_topic, topics_missing, topics_ignored,
      episodes: [{episode, env, task, seed, length, return, success, time_to_success,
                  start_stamp_ns, end_stamp_ns, rejected_actions, timeouts, source,
                  recomputed{length, return, success, time_to_success, timeout_hold_steps},
                  agrees_with_steps}],
      incomplete_episodes, stale_summaries,
      success{episodes, successes, rate, ci95[lo, hi], ci_method: "wilson", by_task},
      returns{count, mean, std, min, p50, p90, p95, p99, max}, time_to_success{...},
      latency{observation_to_action_ms{...}, observations, action_chunks, matched,
              unanswered_observations, unmatched_action_chunks, policy_reported},
      actions{chunks, actions, action_dim, horizon{min, max, mode, histogram},
              per_dim[{dim, name, count, mean, std, min, max, saturation_frac,
                       saturated_low_frac, saturated_high_frac}], saturation_frac,
              non_finite, out_of_range, malformed_chunks},
      chunk_usage{chunks, chunks_used, chunks_unused, mean_actions_used,
                  mean_fraction_used, histogram{used: chunks}, policy_steps,
                  timeout_hold_steps, steps_referencing_unreceived_chunks},
      applied_actions{steps, steps_without_action, bad, max_abs, equal_to_chunk,
                  differs_from_chunk, chunk_not_in_bag} (/sim/step's record of each action the
                  simulation got; bad = not finite, outside [-1, 1], unreadable; a policy step's
                  compared, in float32, with the point of the chunk it names),
      rejections{episode_rejected_actions, episode_timeouts, diagnostics_counters,
                 diagnostics_reasons, diagnostics_error_reports},
      diagnostics{status name: {reports, levels, last_message, last_values}},
      effector{messages, episodes_with_effector}, camera{frames}, trace_episode, warnings,
      plots (with --plots), csv (with --csv),
      videos (with --video): [{episode, path, frames, fps, width, height}]

NaN (e.g. time_to_success of a failed episode) is written as null.  Conventions:
time_to_success (recomputed) = number of steps up to and including the first step with
success=1; latency = recorder receive time of /laser/action_chunk minus that of the
/laser/observation with the same header.stamp; /diagnostics keys containing "latency" are
reported under policy_reported, keys containing reject/drop/invalid/timeout/error/skip/late/nan/
stale/duplicate under rejections (last value: counters are cumulative).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .core import CONTRACT_TOPICS, BagAnalyzer
from .report import comparison_text, text_report, to_json, write_csv


def _labels(bags: list[str]) -> list[str]:
    out: list[str] = []
    for b in bags:
        p = Path(b.rstrip("/"))
        lab = p.stem if p.suffix == ".mcap" else p.name
        base, i = lab, 2
        while lab in out:
            lab = f"{base}-{i}"
            i += 1
        out.append(lab)
    return out


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="laser-analyze",
        description="Analyse LASER rollout bags (MCAP replay): episodes, success rate, "
        "latency, actions, chunk usage, rejections.",
    )
    ap.add_argument("bags", nargs="+", metavar="BAG", help="rosbag2 directory or .mcap file")
    ap.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    ap.add_argument(
        "--csv",
        metavar="FILE_OR_DIR",
        help="FILE.csv: episode table; DIR: episodes/summary/actions/latency.csv",
    )
    ap.add_argument("--plots", metavar="DIR", help="write PNG plots into DIR")
    ap.add_argument(
        "--video",
        metavar="DIR",
        help="write one MP4 per episode into DIR from the camera frames "
        "(recorded with laser-rollout --camera)",
    )
    ap.add_argument(
        "--episode",
        type=int,
        default=None,
        help="episode for the action/effector traces (default: the first)",
    )
    ap.add_argument("-q", "--quiet", action="store_true", help="no warnings on stderr")
    return ap


def _analyze_all(args: argparse.Namespace) -> tuple[list[dict], list[BagAnalyzer]] | None:
    """One report (and its analyzer) per bag, warnings on stderr; None, after a one-line error,
    when a bag cannot be analysed."""
    labels = _labels(args.bags)
    reports, analyzers = [], []
    for bag, lab in zip(args.bags, labels):
        an = BagAnalyzer(bag, episode=args.episode, label=lab)
        try:
            rep = an.run()
        except (FileNotFoundError, ValueError, OSError) as exc:
            print(f"laser-analyze: error: {bag}: {exc}", file=sys.stderr)
            return None
        if sum(rep["messages_by_topic"].values()) == 0:
            # an empty or unreadable file is not an empty rollout: say so and fail
            print(
                f"laser-analyze: error: {bag}: no messages could be read (empty, not an MCAP file, "
                f"or truncated before its first chunk)",
                file=sys.stderr,
            )
            return None
        if not rep["decoded_messages"]:
            print(f"laser-analyze: error: {bag}: {_not_a_rollout(rep)}", file=sys.stderr)
            return None
        if not args.quiet:
            for w in rep["warnings"]:
                print(f"warning: {lab}: {w}", file=sys.stderr)
        reports.append(rep)
        analyzers.append(an)
    return reports, analyzers


def _print_text(args: argparse.Namespace, reports: list[dict], video_plans: list) -> None:
    """The text reports (and the comparison of several bags), then what was written where."""
    out = [text_report(r) for r in reports]
    if len(reports) > 1:
        out.append(comparison_text(reports))
    if args.plots:
        out.append("plots: " + ", ".join(sorted({p for r in reports for p in r.get("plots", [])})))
    if args.video:
        out.append(
            "videos: "
            + ", ".join(
                f"{v['path']} ({v['frames']} frames)" for r in reports for v in r.get("videos", [])
            )
            + f" at {video_plans[0].fps:g} fps"
        )
    if args.csv:
        out.append("csv: " + ", ".join(reports[0].get("csv", [])))
    sys.stdout.write("\n\n".join(out) + "\n")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    analysed = _analyze_all(args)
    if analysed is None:
        return 2
    reports, analyzers = analysed

    video_plans = []
    if args.video:
        from .video import VideoError, no_frames, plan_videos

        root = Path(args.video)
        for rep in reports:
            # before writing anything: every bag has frames, no video would be overwritten
            try:
                if not rep["camera"]["frames"]:
                    raise no_frames(rep["bag"])
                video_plans.append(
                    plan_videos(rep["bag"], root if len(reports) == 1 else root / rep["label"])
                )
            except VideoError as exc:
                print(f"laser-analyze: error: {exc}", file=sys.stderr)
                return 2

    if args.plots:
        from .plots import plot_comparison, write_plots

        root = Path(args.plots)
        root.mkdir(parents=True, exist_ok=True)
        for rep, an in zip(reports, analyzers):
            d = root if len(reports) == 1 else root / rep["label"]
            rep["plots"] = [str(p) for p in write_plots(rep, an, d)]
        if len(reports) > 1:
            p = plot_comparison(reports, analyzers, root / "compare.png")
            for rep in reports:
                rep.setdefault("plots", []).append(str(p))

    for rep, plan in zip(reports, video_plans):
        try:
            rep["videos"] = plan.write()
        except VideoError as exc:
            print(f"laser-analyze: error: {exc}", file=sys.stderr)
            return 2

    if args.csv:
        samples = {
            rep["label"]: [(s, d / 1e6) for s, d in zip(an.lat_stamp, an.lat_ns)]
            for rep, an in zip(reports, analyzers)
        }
        files = write_csv(args.csv, reports, samples)
        for rep in reports:
            rep["csv"] = [str(f) for f in files]

    if args.json:
        sys.stdout.write(to_json(reports) + "\n")
    else:
        _print_text(args, reports, video_plans)
    mixed = [r for r in reports if r["mixed_sources"]]
    for r in mixed:  # after the report (it shows what was mixed), one line per bag
        print(
            f"laser-analyze: error: {r['bag']}: mixed sources, not one rollout: "
            f"{r['mixed_sources'][0]}"
            + (
                f" (and {len(r['mixed_sources']) - 1} more signs)"
                if len(r["mixed_sources"]) > 1
                else ""
            ),
            file=sys.stderr,
        )
    return 3 if mixed else 0


def _not_a_rollout(rep: dict) -> str:
    """Why a bag with messages has nothing to analyse (one line)."""
    topics = rep["messages_by_topic"]
    rollout = [t for t in topics if t in CONTRACT_TOPICS]
    if not rollout:
        shown = ", ".join(sorted(topics)[:5]) + (", ..." if len(topics) > 5 else "")
        return (
            f"no LASER rollout topics (docs/topics.md) in it; it holds {shown}: not a rollout bag"
        )
    return (
        f"none of the {sum(topics[t] for t in rollout)} messages on the rollout topics "
        f"({', '.join(sorted(rollout))}) decode as their contract types"
    )


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
