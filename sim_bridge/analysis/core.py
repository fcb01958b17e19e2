"""One streaming pass over a rollout bag -> a report (plain dict, JSON-serialisable).

Memory: constant except per-episode aggregates, one float per received action chunk (the
latency sample), a bounded window of pending observations/chunks, and the traces of the one
episode chosen for plots.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from sim_bridge.bag.reader import missing_bag_files, resolve_bag_files

from . import cdr

from .mcapstream import ChannelInfo, McapStream, ScanResult
from .policies import PolicyTrack
from .sources import SourceCheck
from . import summary
from .summary import ANSWER_BEFORE_QUESTION_NS, CONTRACT_TOPICS, PENDING_MAX, number

SCHEMA_VERSION = "laser-analyze/1"

_USAGE_WINDOW = 512
_JOIN_WINDOW = 1024


def _norm_type(name: str) -> str:
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


def _episode_of_frame(frame: str) -> int | None:
    head, sep, _ = frame.partition(":")
    if not sep:
        return None
    try:
        return int(head)
    except ValueError:
        return None


class BagAnalyzer:
    """Analyse one bag (rosbag2 directory, or a lone ``.mcap`` file).

    ``episode``: the episode whose action/effector traces are kept for plots (default: the
    first one in the bag).
    """

    def __init__(
        self,
        bag: str | Path,
        *,
        episode: int | None = None,
        label: str | None = None,
        keep_samples: bool = True,
    ):
        self.bag = Path(bag)
        self.label = label or (self.bag.stem if self.bag.suffix == ".mcap" else self.bag.name)
        self.sel_episode = episode
        self.keep_samples = keep_samples
        self.warnings: list[str] = []
        self._init_latency_and_actions()
        self._init_usage_and_applied()
        self._init_episodes_and_traces()

    def _init_latency_and_actions(self) -> None:
        """The counters of observation -> chunk latency and of the chunks' actions."""
        # latency
        self._pending_obs: dict[int, int] = {}
        self._pending_chunks: dict[int, int] = {}
        self.lat_ns: list[int] = []
        self.lat_stamp: list[int] = []
        self.unanswered = 0
        self.unmatched_chunks = 0
        self.answered_before_asked = 0  # a chunk recorded before its observation: not a latency
        self.n_obs = 0
        # actions
        self.n_chunks = 0
        self.action_dim: int | None = None
        self.horizons: Counter[int] = Counter()
        self._act_rows: list[tuple] = []
        self._act_n = 0
        self._act_sum: np.ndarray | None = None
        self._act_sq: np.ndarray | None = None
        self._act_min: np.ndarray | None = None
        self._act_max: np.ndarray | None = None
        self._act_sat: np.ndarray | None = None
        self._act_sat_lo: np.ndarray | None = None
        self._act_sat_hi: np.ndarray | None = None
        self.act_nonfinite = 0
        self.act_out_of_range = 0
        self.malformed_chunks = 0

    def _init_usage_and_applied(self) -> None:
        """The counters of chunk usage and of the actions the bridge applied."""
        # chunk usage
        self._chunk_h: dict[int, int] = {}
        self._usage: dict[int, int] = {}
        self.usage_hist: Counter[int] = Counter()
        self.usage_frac_sum = 0.0
        self.usage_frac_n = 0
        self.chunks_unused = 0
        self.chunks_unknown_h = 0
        self.policy_steps = 0
        self.hold_steps = 0
        # the actions the bridge applied, as its /sim/step records say (key ``action``)
        self.applied_n = 0
        self.applied_without = 0
        self.applied_bad_values = 0
        self.applied_max_abs = 0.0
        self.applied_equal = 0  # a policy step's action == its chunk's point (float32)
        self.applied_differs = 0  # ... != : the bridge applied what the policy did not send
        self.applied_unverified = 0  # its chunk is not in the bag (or not in the window)
        # recent chunks' points, rounded to float32
        self._chunk_f32: dict[int, list[list[float]]] = {}
        # policy steps logged before the chunk they name (DDS may deliver the bridge's step to the
        # recorder before the policy's chunk): observation stamp -> [(chunk index, action)]
        self._applied_waiting: dict[int, list[tuple[int, list[float]]]] = {}
        self._last_final_stamp = -1

    def _init_episodes_and_traces(self) -> None:
        """Per-episode records, effector and diagnostics counts, the selected episode's traces and
        what the bag's files and topics held."""
        # episodes: ep -> [n, ret, first_success_n, term, trunc, holds, t0, t1]
        self.steps: dict[int, list] = {}
        self.summaries: dict[int, dict[str, Any]] = {}
        self.stale_summaries: list[int] = []
        # effector
        self.n_effector = 0
        self._step_ep: dict[int, int] = {}
        self._eff_pending: dict[int, tuple] = {}
        self.eff_by_episode: Counter[int] = Counter()
        # diagnostics
        self.diag: dict[str, dict[str, Any]] = {}
        self.n_diag = 0
        # traces of the selected episode
        self.sel_chunks: dict[int, list] = {}
        self.sel_steps: list[tuple] = []  # (n, obs_stamp, chunk_index, source, reward, stamp)
        self.sel_effector: list[tuple] = []  # (stamp, x, y, z)
        self.decode_errors: Counter[str] = Counter()
        self.type_mismatch: dict[str, str] = {}
        self.scans: list[ScanResult] = []
        self.topic_counts: dict[str, int] = {}
        self.topic_types: dict[str, str] = {}
        self.files: list[Path] = []
        self.meta: dict | None = None
        self.sources = SourceCheck()  # one rollout, or two bridges / policy nodes mixed?
        self.policies = PolicyTrack()  # which policy (hot swaps) answered which episode
        self.handled_topics: set[str] = set()  # topics decoded (not only counted)

    # ------------------------------------------------------------------ dispatch
    def _on_channel(self, ch: ChannelInfo):
        topic = ch.topic
        self.topic_types.setdefault(topic, ch.type_name)
        want = CONTRACT_TOPICS.get(topic)
        if want is None:
            return None  # unknown topic: counted, not decoded
        if ch.message_encoding and ch.message_encoding != "cdr":
            self.type_mismatch[topic] = f"message encoding {ch.message_encoding!r}"
            return None
        if ch.type_name and _norm_type(ch.type_name) != want:
            self.type_mismatch[topic] = ch.type_name
            return None
        fn = {
            "/laser/observation": self._h_obs,
            "/laser/action_chunk": self._h_chunk,
            "/sim/step": self._h_step,
            "/sim/effector": self._h_effector,
            "/sim/episode": self._h_episode,
            "/diagnostics": self._h_diag,
        }.get(topic)  # /clock, the camera: counted only (frames: analysis.video)
        if fn is not None:
            self.handled_topics.add(topic)
        return fn

    def _select(self, ep: int | None) -> None:
        if self.sel_episode is None and ep is not None:
            self.sel_episode = ep

    # ------------------------------------------------------------------ handlers
    def _h_obs(self, buf, s, e, log):
        stamp, frame = cdr.decode_header(buf, s, e)
        self.n_obs += 1
        self.sources.observation(stamp, buf[s:e])
        if self.sel_episode is None:
            self._select(_episode_of_frame(frame))
        t = self._pending_chunks.pop(stamp, None)
        if t is not None:
            self._latency(stamp, t - log)
            return
        po = self._pending_obs
        po[stamp] = log
        if len(po) > PENDING_MAX:
            for k in list(po)[: PENDING_MAX // 2]:
                del po[k]
                self.unanswered += 1

    def _latency(self, stamp: int, dt: int) -> None:
        # the recorder gets the two topics on their own paths: a chunk can be logged a few ms
        # before its observation; one logged far earlier names a stamp its sender set ahead
        if dt < -ANSWER_BEFORE_QUESTION_NS:
            self.answered_before_asked += 1
        self.lat_ns.append(dt)
        if self.keep_samples:
            self.lat_stamp.append(stamp)

    def _h_chunk(self, buf, s, e, log):
        stamp, frame, nj, points = cdr.decode_joint_trajectory(buf, s, e)
        self.n_chunks += 1
        self.sources.chunk(stamp, buf[s:e])
        t = self._pending_obs.pop(stamp, None)
        if t is not None:
            self._latency(stamp, log - t)
        else:
            pc = self._pending_chunks
            pc[stamp] = log
            if len(pc) > PENDING_MAX:
                for k in list(pc)[: PENDING_MAX // 2]:
                    del pc[k]
                    self.unmatched_chunks += 1
        h = len(points)
        self.horizons[h] += 1
        if self.action_dim is None and points:
            self.action_dim = len(points[0])
        A = self.action_dim
        ok = [p for p in points if len(p) == A]
        if len(ok) != h:
            self.malformed_chunks += 1
        if ok:
            self._act_rows.extend(ok)
            if len(self._act_rows) >= 8192:
                summary.flush_actions(self)
        self._chunk_h[stamp] = h
        if ok and len(ok) == h:  # what the bridge applies is float32: compare in float32
            cf = self._chunk_f32
            n = h * A
            try:
                flat = struct.unpack(f"<{n}f", struct.pack(f"<{n}f", *[x for p in ok for x in p]))
                cf[stamp] = pts = [list(flat[i : i + A]) for i in range(0, n, A)]
                for j, a in self._applied_waiting.pop(stamp, ()):
                    summary.compare_applied(self, pts, j, a)
            except (
                OverflowError,
                struct.error,
            ):  # beyond float32: no bridge applies it (counted above)
                pass
            if len(cf) > PENDING_MAX:
                for k in list(cf)[: PENDING_MAX // 2]:
                    del cf[k]
        ep = _episode_of_frame(frame)
        if self.sel_episode is None:
            self._select(ep)
        if ep is not None and ep == self.sel_episode:
            self.sel_chunks[stamp] = points

    def _h_step(self, buf, s, e, log):
        stamp, statuses = cdr.decode_diagnostic_array(buf, s, e)
        vals = None
        for st in statuses:
            if st[1] == "sim_bridge/step":
                vals = st[4]
                break
        if vals is None:
            if not statuses:
                return
            vals = statuses[0][4]
        ep = int(vals["episode"])
        self.sources.step(ep, number(vals.get("step"), as_int=True))
        reward = float(vals.get("reward", "nan"))
        succ = vals.get("success", "0") in ("1", "1.0", "true", "True")
        obs_stamp = int(vals.get("obs_stamp_ns", "-1"))
        src = vals.get("action_source", "policy")
        summary.check_applied(
            self,
            vals.get("action"),
            obs_stamp if src == "policy" else None,
            vals.get("chunk_index"),
        )
        rec = self.steps.get(ep)
        if rec is None:
            rec = self.steps[ep] = [0, 0.0, None, 0, 0, 0, stamp, stamp]
            if self.sel_episode is None:
                self._select(ep)
        rec[0] += 1
        rec[1] += reward
        if succ and rec[2] is None:
            rec[2] = rec[0]
        if vals.get("terminated", "0") == "1":
            rec[3] = 1
        if vals.get("truncated", "0") == "1":
            rec[4] = 1
        if stamp < rec[6]:
            rec[6] = stamp
        if stamp > rec[7]:
            rec[7] = stamp
        if src == "policy":
            self.policy_steps += 1
            self.policies.policy_step(ep, obs_stamp)
            u = self._usage
            u[obs_stamp] = u.get(obs_stamp, 0) + 1
            if len(u) > _USAGE_WINDOW:
                summary.finalize_usage(self, _USAGE_WINDOW // 2)
        else:
            rec[5] += 1
            self.hold_steps += 1
        if ep == self.sel_episode:
            j = number(vals.get("chunk_index"), 0, as_int=True)
            self.sel_steps.append((rec[0], obs_stamp, j, src, reward, stamp))
        # effector join (effector stamps equal step stamps)
        pend = self._eff_pending.pop(stamp, None)
        if pend is not None:
            self._effector_of(ep, stamp, pend)
        else:
            se = self._step_ep
            se[stamp] = ep
            if len(se) > _JOIN_WINDOW:
                for k in list(se)[: _JOIN_WINDOW // 2]:
                    del se[k]

    def _h_effector(self, buf, s, e, log):
        stamp, _frame, xyz = cdr.decode_point_stamped(buf, s, e)
        self.n_effector += 1
        ep = self._step_ep.pop(stamp, None)
        if ep is None:
            pe = self._eff_pending
            pe[stamp] = xyz
            if len(pe) > _JOIN_WINDOW:
                for k in list(pe)[: _JOIN_WINDOW // 2]:
                    del pe[k]
            return
        self._effector_of(ep, stamp, xyz)

    def _effector_of(self, ep: int, stamp: int, xyz) -> None:
        self.eff_by_episode[ep] += 1
        if ep == self.sel_episode:
            self.sel_effector.append((stamp, xyz[0], xyz[1], xyz[2]))

    def _h_episode(self, buf, s, e, log):
        stamp, statuses = cdr.decode_diagnostic_array(buf, s, e)
        for st in statuses:
            if st[1] == "sim_bridge/episode" or len(statuses) == 1:
                v = st[4]
                ep = number(v.get("episode"), as_int=True)
                if ep is None:
                    continue
                self.sources.summary(ep, repr(sorted(v.items())).encode())
                self.summaries[ep] = {
                    "episode": ep,
                    "env": v.get("env", ""),
                    "task": v.get("task", ""),
                    "seed": number(v.get("seed"), as_int=True),
                    "length": number(v.get("length"), as_int=True),
                    "return": number(v.get("return"), math.nan),
                    "success": number(v.get("success"), 0, as_int=True),
                    "time_to_success": number(v.get("time_to_success"), math.nan),
                    "start_stamp_ns": number(v.get("start_stamp_ns"), as_int=True),
                    "end_stamp_ns": number(v.get("end_stamp_ns"), as_int=True),
                    "rejected_actions": number(v.get("rejected_actions"), 0, as_int=True),
                    "timeouts": number(v.get("timeouts"), 0, as_int=True),
                }
                if self.sel_episode is None:
                    self._select(ep)

    def _h_diag(self, buf, s, e, log):
        stamp, statuses = cdr.decode_diagnostic_array(buf, s, e)
        self.n_diag += 1
        for level, name, message, hw, vals in statuses:
            self.sources.status(name, hw, vals)
            self.policies.status(hw, vals)
            summary.tally_status(self.diag, level, name, message, vals)

    # ------------------------------------------------------------------ run
    def report(self) -> dict[str, Any]:
        """The report of what the pass has read so far (sim_bridge/analysis/summary.py)."""
        return summary.report(self)

    def traces(self) -> dict[str, Any]:
        """The chosen episode's traces, for the plots."""
        return summary.traces(self)

    def run(self) -> dict[str, Any]:
        bag_dir, files, meta = resolve_bag_files(self.bag)
        self.files = files
        self.meta = meta
        if bag_dir is not None and meta is None:
            self.warnings.append(
                f"{self.bag}: no (readable) metadata.yaml; reading "
                f"{', '.join(f.name for f in files)}"
            )
        for name in missing_bag_files(bag_dir, meta):
            self.warnings.append(
                f"metadata.yaml lists {name}, which is not in the bag directory: "
                f"its messages are missing from this analysis"
            )
        for path in files:
            st = McapStream(path, self._on_channel)
            st.on_decode_error = lambda ch, exc: self.decode_errors.update([ch.topic])
            res = st.scan()
            self.scans.append(res)
            for cid, n in st.counts.items():
                ch = st.channels.get(cid)
                if ch is not None:
                    self.topic_counts[ch.topic] = self.topic_counts.get(ch.topic, 0) + n
            for d in res.damaged:
                self.warnings.append(f"{d}; the episodes of the intact chunks are reported")
            if res.truncated:
                expect = ""
                if meta and meta.get("message_count"):
                    expect = f"; metadata.yaml lists {meta['message_count']} in the bag"
                self.warnings.append(
                    f"{path}: truncated ({res.error}); recovered {res.messages} complete "
                    f"messages in {res.chunks} chunks, up to byte {res.bytes_ok} of "
                    f"{res.bytes_total} (the last complete chunk){expect}"
                )
        summary.flush_actions(self)
        summary.finalize_usage(self, None)
        return summary.report(self)

    # ------------------------------------------------------------------ report

    # ------------------------------------------------------------------ traces for plots


def analyze_bag(
    bag: str | Path, *, episode: int | None = None, label: str | None = None
) -> tuple[dict[str, Any], BagAnalyzer]:
    """Analyse one bag; returns ``(report, analyzer)`` (the analyzer holds plot traces)."""
    an = BagAnalyzer(bag, episode=episode, label=label)
    return an.run(), an


def compare(reports: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per bag with the headline numbers (the comparison table)."""
    rows = []
    for r in reports:
        lat = r["latency"]["observation_to_action_ms"]
        s = r["success"]
        rows.append(
            {
                "label": r["label"],
                "bag": r["bag"],
                "episodes": s["episodes"],
                "successes": s["successes"],
                "success_rate": s["rate"],
                "ci95_low": s["ci95"][0],
                "ci95_high": s["ci95"][1],
                "mean_return": r["returns"]["mean"],
                "mean_length": (sum(e["length"] or 0 for e in r["episodes"]) / len(r["episodes"]))
                if r["episodes"]
                else None,
                "latency_p50_ms": lat["p50"],
                "latency_p95_ms": lat["p95"],
                "mean_actions_used": r["chunk_usage"]["mean_actions_used"],
                "saturation_frac": r["actions"]["saturation_frac"],
                "rejected_actions": r["rejections"]["episode_rejected_actions"],
                "timeouts": r["rejections"]["episode_timeouts"],
                "truncated": r["truncated"],
            }
        )
    return rows
