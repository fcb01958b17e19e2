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
from laser_ros.topics import CAMERA, OPTIONAL_TOPICS, TOPIC_TYPES

from .mcapstream import ChannelInfo, McapStream, ScanResult
from .policies import PolicyTrack
from .sources import SourceCheck
from .stats import summarize, wilson_interval

SCHEMA_VERSION = "laser-analyze/1"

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
_SAT_EPS = 1e-9
_PENDING_MAX = 4096
_USAGE_WINDOW = 512
_JOIN_WINDOW = 1024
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


def _number(v: Any, default: Any = None, *, as_int: bool = False) -> Any:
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
        if len(po) > _PENDING_MAX:
            for k in list(po)[: _PENDING_MAX // 2]:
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
            if len(pc) > _PENDING_MAX:
                for k in list(pc)[: _PENDING_MAX // 2]:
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
                self._flush_actions()
        self._chunk_h[stamp] = h
        if ok and len(ok) == h:  # what the bridge applies is float32: compare in float32
            cf = self._chunk_f32
            n = h * A
            try:
                flat = struct.unpack(f"<{n}f", struct.pack(f"<{n}f", *[x for p in ok for x in p]))
                cf[stamp] = pts = [list(flat[i : i + A]) for i in range(0, n, A)]
                for j, a in self._applied_waiting.pop(stamp, ()):
                    self._compare_applied(pts, j, a)
            except (
                OverflowError,
                struct.error,
            ):  # beyond float32: no bridge applies it (counted above)
                pass
            if len(cf) > _PENDING_MAX:
                for k in list(cf)[: _PENDING_MAX // 2]:
                    del cf[k]
        ep = _episode_of_frame(frame)
        if self.sel_episode is None:
            self._select(ep)
        if ep is not None and ep == self.sel_episode:
            self.sel_chunks[stamp] = points

    def _flush_actions(self) -> None:
        if not self._act_rows:
            return
        a = np.asarray(self._act_rows, dtype=np.float64)
        self._act_rows = []
        fin = np.isfinite(a)
        if not fin.all():
            self.act_nonfinite += int((~fin).sum())
            a = np.where(fin, a, np.nan)
        self.act_out_of_range += int(np.nansum(np.abs(a) > 1.0 + 1e-6))
        if self._act_sum is None:
            A = a.shape[1]
            self._act_sum = np.zeros(A)
            self._act_sq = np.zeros(A)
            self._act_min = np.full(A, np.inf)
            self._act_max = np.full(A, -np.inf)
            self._act_sat = np.zeros(A)
            self._act_sat_lo = np.zeros(A)
            self._act_sat_hi = np.zeros(A)
            self._act_cnt = np.zeros(A)
        valid = ~np.isnan(a)
        a0 = np.where(valid, a, 0.0)
        self._act_cnt += valid.sum(0)
        self._act_sum += a0.sum(0)
        self._act_sq += (a0 * a0).sum(0)
        self._act_min = np.fmin(self._act_min, np.nanmin(np.where(valid, a, np.inf), 0))
        self._act_max = np.fmax(self._act_max, np.nanmax(np.where(valid, a, -np.inf), 0))
        hi = a0 >= 1.0 - _SAT_EPS
        lo = a0 <= -1.0 + _SAT_EPS
        self._act_sat_hi += hi.sum(0)
        self._act_sat_lo += lo.sum(0)
        self._act_sat += (hi | lo).sum(0)
        self._act_n += a.shape[0]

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
        self.sources.step(ep, _number(vals.get("step"), as_int=True))
        reward = float(vals.get("reward", "nan"))
        succ = vals.get("success", "0") in ("1", "1.0", "true", "True")
        obs_stamp = int(vals.get("obs_stamp_ns", "-1"))
        src = vals.get("action_source", "policy")
        self._applied(
            vals.get("action"), obs_stamp if src == "policy" else None, vals.get("chunk_index")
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
                self._finalize_usage(_USAGE_WINDOW // 2)
        else:
            rec[5] += 1
            self.hold_steps += 1
        if ep == self.sel_episode:
            j = _number(vals.get("chunk_index"), 0, as_int=True)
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

    def _applied(self, text: str | None, obs_stamp: int | None, chunk_index: str | None) -> None:
        """Check one applied action (``/sim/step``'s ``action``): finite, in [-1, 1], and for a
        policy step (``obs_stamp`` given) equal in float32 to the point of the chunk it names."""
        if text is None:  # a bag from a bridge before the key existed
            self.applied_without += 1
            return
        self.applied_n += 1
        try:
            a = [float(x) for x in text.split(",")]
        except ValueError:  # unparsable or empty: not a valid command
            self.applied_bad_values += 1
            return
        mags = [abs(v) for v in a]
        if not all(
            v <= 1.0 for v in mags
        ):  # `not <=`: NaN anywhere counts too (max() would skip it)
            self.applied_bad_values += 1
            return
        if max(mags) > self.applied_max_abs:
            self.applied_max_abs = max(mags)
        if obs_stamp is None:
            return
        points = self._chunk_f32.get(obs_stamp)
        j = _number(chunk_index, -1, as_int=True)
        if points is not None:
            self._compare_applied(points, j, a)
            return
        w = self._applied_waiting  # the chunk may still come: compared when it does
        w.setdefault(obs_stamp, []).append((j, a))
        if len(w) > _PENDING_MAX:
            for k in list(w)[: _PENDING_MAX // 2]:
                self.applied_unverified += len(w.pop(k))

    def _compare_applied(self, points: list[list[float]], j: int, a: list[float]) -> None:
        if not 0 <= j < len(points):
            self.applied_unverified += 1
        elif points[j] == a:
            self.applied_equal += 1
        else:
            self.applied_differs += 1

    def _applied_stats(self) -> dict[str, Any]:
        # steps whose chunk never came: not in the bag
        self.applied_unverified += sum(len(v) for v in self._applied_waiting.values())
        self._applied_waiting.clear()
        if self.applied_bad_values:
            self.warnings.append(
                f"{self.applied_bad_values} applied action(s) in /sim/step are not finite, not in "
                "[-1, 1] or unreadable: the simulation got a bad command"
            )
        if self.applied_differs:
            why = (
                "the bag mixes sources (MIXED SOURCES below): another source's chunk of that "
                "stamp was applied"
                if self.sources.mixed()
                else "the simulation got what the policy did not send"
            )
            self.warnings.append(
                f"{self.applied_differs} policy step(s) in /sim/step applied an action that "
                f"differs from the point of the chunk they name: {why}"
            )
        return {
            "steps": self.applied_n,
            "steps_without_action": self.applied_without,
            "bad": self.applied_bad_values,
            "max_abs": self.applied_max_abs if self.applied_n else None,
            "equal_to_chunk": self.applied_equal,
            "differs_from_chunk": self.applied_differs,
            "chunk_not_in_bag": self.applied_unverified,
        }

    def _finalize_usage(self, n: int | None) -> None:
        u = self._usage
        keys = list(u) if n is None else list(u)[:n]
        ch = self._chunk_h
        for k in keys:
            used = u.pop(k)
            h = ch.pop(k, None)
            self.usage_hist[used] += 1
            if h:
                self.usage_frac_sum += used / h
                self.usage_frac_n += 1
            else:
                self.chunks_unknown_h += 1
            if k > self._last_final_stamp:
                self._last_final_stamp = k
        # chunks older than everything finalised and never used by a step: unused
        if ch:
            lim = self._last_final_stamp
            stale = [k for k in ch if k < lim and k not in u]
            if n is None:
                stale = [k for k in ch if k not in u]
            for k in stale:
                del ch[k]
                self.chunks_unused += 1
                self.usage_hist[0] += 1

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
                ep = _number(v.get("episode"), as_int=True)
                if ep is None:
                    continue
                self.sources.summary(ep, repr(sorted(v.items())).encode())
                self.summaries[ep] = {
                    "episode": ep,
                    "env": v.get("env", ""),
                    "task": v.get("task", ""),
                    "seed": _number(v.get("seed"), as_int=True),
                    "length": _number(v.get("length"), as_int=True),
                    "return": _number(v.get("return"), math.nan),
                    "success": _number(v.get("success"), 0, as_int=True),
                    "time_to_success": _number(v.get("time_to_success"), math.nan),
                    "start_stamp_ns": _number(v.get("start_stamp_ns"), as_int=True),
                    "end_stamp_ns": _number(v.get("end_stamp_ns"), as_int=True),
                    "rejected_actions": _number(v.get("rejected_actions"), 0, as_int=True),
                    "timeouts": _number(v.get("timeouts"), 0, as_int=True),
                }
                if self.sel_episode is None:
                    self._select(ep)

    def _h_diag(self, buf, s, e, log):
        stamp, statuses = cdr.decode_diagnostic_array(buf, s, e)
        self.n_diag += 1
        for level, name, message, hw, vals in statuses:
            self.sources.status(name, hw, vals)
            self.policies.status(hw, vals)
            d = self.diag.get(name)
            if d is None:
                d = self.diag[name] = {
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
                    x = _number(v)
                    if x is None or math.isnan(x):
                        continue
                    agg = d["numeric"].get(k)
                    if agg is None:
                        agg = d["numeric"][k] = [0, 0.0, x, x]
                    agg[0] += 1
                    agg[1] += x
                    agg[2] = min(agg[2], x)
                    agg[3] = max(agg[3], x)

    # ------------------------------------------------------------------ run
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
        self._flush_actions()
        self._finalize_usage(None)
        return self.report()

    # ------------------------------------------------------------------ report
    def report(self) -> dict[str, Any]:
        missing, ignored, mixed = self._topic_warnings()
        decoded = sum(
            self.topic_counts.get(t, 0) - self.decode_errors.get(t, 0) for t in self.handled_topics
        )
        episodes, incomplete = self._episode_table()
        rets = [e["return"] for e in episodes]
        tts = [
            e["time_to_success"]
            for e in episodes
            if e["success"] and not math.isnan(e["time_to_success"])
        ]
        latency = self._latency_stats()
        actions = self._action_stats()
        usage = self._usage_stats()
        rejections = self._rejections(episodes)
        sel = self.sel_episode
        report = {
            "bag": str(self.bag),
            "label": self.label,
            "files": [str(f) for f in self.files],
            "complete": all(s.complete for s in self.scans),
            "truncated": any(s.truncated for s in self.scans),
            "damaged_chunks": [d.to_dict() for s in self.scans for d in s.damaged],
            "recovered_messages": sum(s.messages for s in self.scans),
            "bytes": {
                "total": sum(s.bytes_total for s in self.scans),
                "read": sum(s.bytes_ok for s in self.scans),
            },
            "metadata_yaml": self.meta is not None,
            "decoded_messages": decoded,
            "mixed_sources": mixed,
            "sources": self.sources.to_dict(),
            "messages_by_topic": dict(sorted(self.topic_counts.items())),
            "topics_missing": missing,
            "topics_ignored": ignored,
            "episodes": episodes,
            "incomplete_episodes": incomplete,
            "stale_summaries": list(self.stale_summaries),
            "success": _success_stats(episodes),
            "returns": summarize(rets),
            "time_to_success": summarize(tts),
            "latency": latency,
            "actions": actions,
            "chunk_usage": usage,
            "applied_actions": self._applied_stats(),
            "rejections": rejections,
            "diagnostics": self._diagnostics_summary(),
            "policies": self.policies.report(self.warnings),
            "effector": {
                "messages": self.n_effector,
                "episodes_with_effector": len(self.eff_by_episode),
            },
            "camera": {
                "frames": 0 if CAMERA in self.type_mismatch else self.topic_counts.get(CAMERA, 0)
            },
            "trace_episode": sel,
            "warnings": list(self.warnings),
        }
        return report

    def _topic_warnings(self) -> tuple[list[str], list[str], list[str]]:
        """Warn of missing or mistyped contract topics, undecodable messages and mixed sources;
        returns (missing topics, ignored topics, mixed-source signs)."""
        W = self.warnings
        present = {t for t, n in self.topic_counts.items() if n > 0}
        # an optional topic (the camera) is missing only if it is there with the wrong type
        missing = [
            t
            for t in CONTRACT_TOPICS
            if t in self.type_mismatch or (t not in present and t not in OPTIONAL_TOPICS)
        ]
        for t in missing:
            why = (
                f" (type {self.type_mismatch[t]}, expected {CONTRACT_TOPICS[t]})"
                if t in self.type_mismatch
                else ""
            )
            W.append(f"topic {t} missing from the bag{why}: {_MISSING_EFFECT[t]}")
        ignored = sorted(t for t in self.topic_counts if t not in CONTRACT_TOPICS)
        for t, n in sorted(self.decode_errors.items()):
            W.append(f"{n} messages on {t} could not be decoded")
        mixed = self.sources.mixed()
        W += [f"MIXED SOURCES: {m}" for m in mixed]
        W += self.sources.stamp_warnings()
        if self.answered_before_asked:
            W.append(
                f"{self.answered_before_asked} action chunk(s) recorded more than "
                f"{ANSWER_BEFORE_QUESTION_NS // 10**6} ms before the observation whose stamp they "
                "carry (a negative latency): a stamp reused or set ahead by its sender"
            )
        return missing, ignored, mixed

    def _latency_stats(self) -> dict[str, Any]:
        """Observation -> chunk latency from the bag's stamps, and what the nodes reported."""
        lat_ms = np.asarray(self.lat_ns, dtype=np.float64) / 1e6
        policy_reported: dict[str, Any] = {}
        for name, d in self.diag.items():
            for k, (n, s, mn, mx) in d["numeric"].items():
                policy_reported[f"{name}/{k}"] = {
                    "count": n,
                    "mean": s / n,
                    "min": mn,
                    "max": mx,
                    "last": _number(d["last"].get(k)),
                }
        return {
            "observation_to_action_ms": summarize(lat_ms.tolist()),
            "observations": self.n_obs,
            "action_chunks": self.n_chunks,
            "matched": int(lat_ms.size),
            "unanswered_observations": self.unanswered + len(self._pending_obs),
            "unmatched_action_chunks": self.unmatched_chunks + len(self._pending_chunks),
            "answered_before_asked": self.answered_before_asked,
            "policy_reported": policy_reported,
        }

    def _diagnostics_summary(self) -> dict[str, Any]:
        """Per /diagnostics status name: reports, levels, the last message and values."""
        return {
            name: {
                "reports": d["reports"],
                "levels": {_LEVELS.get(k, str(k)): v for k, v in sorted(d["levels"].items())},
                "last_message": d["last_message"],
                "last_values": dict(d["last"]),
            }
            for name, d in sorted(self.diag.items())
        }

    def _episode_table(self) -> tuple[list[dict], list[dict]]:
        """(episodes, incomplete): each /sim/episode summary checked against its /sim/step
        records, or without any summary the episodes /sim/step shows finished; and the episodes
        with /sim/step records but no summary (not counted)."""
        W = self.warnings
        episodes = self._summarised_episodes()
        incomplete = []
        no_summaries = not self.summaries
        for ep in sorted(self.steps):
            if ep in self.summaries:
                continue
            st = self.steps[ep]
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

    def _summarised_episodes(self) -> list[dict]:
        """One row per /sim/episode summary of this recording, checked against its /sim/step
        records where the bag has them; summaries replayed from before the recording are left
        out (``stale_summaries``)."""
        episodes = []
        have_steps = bool(self.steps)
        for ep in sorted(self.summaries):
            row = dict(self.summaries[ep])
            row["source"] = "summary"
            st = self.steps.get(ep)
            if st is not None:
                self._check_summary(ep, row, st)
            elif have_steps:
                # /sim/episode is transient-local: a recorder that joins late receives the
                # summaries of episodes run before it started.  Not part of this recording.
                self.stale_summaries.append(ep)
                continue
            else:
                row["recomputed"] = None
                row["agrees_with_steps"] = None
            episodes.append(row)
        if self.stale_summaries:
            self.warnings.append(
                f"/sim/episode summaries without any /sim/step in the bag (episodes "
                f"{', '.join(map(str, self.stale_summaries))}): transient-local replays from "
                f"before the recording started?  Not counted"
            )
        return episodes

    def _check_summary(self, ep: int, row: dict, st: list) -> None:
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
            self.warnings.append(
                f"episode {ep}: /sim/episode summary disagrees with /sim/step "
                f"(summary vs recomputed): {'; '.join(diffs)}"
            )

    def _action_stats(self) -> dict[str, Any]:
        A = self.action_dim or 0
        per_dim = []
        if self._act_sum is not None:
            for i in range(A):
                n = self._act_cnt[i]
                mean = self._act_sum[i] / n if n else float("nan")
                var = max(0.0, self._act_sq[i] / n - mean * mean) if n else float("nan")
                per_dim.append(
                    {
                        "dim": i,
                        "name": f"a{i}",
                        "count": int(n),
                        "mean": float(mean),
                        "std": float(math.sqrt(var)) if n else float("nan"),
                        "min": float(self._act_min[i]),
                        "max": float(self._act_max[i]),
                        "saturation_frac": float(self._act_sat[i] / n) if n else float("nan"),
                        "saturated_low_frac": float(self._act_sat_lo[i] / n) if n else float("nan"),
                        "saturated_high_frac": float(self._act_sat_hi[i] / n)
                        if n
                        else float("nan"),
                    }
                )
        total = (
            float(self._act_sat.sum() / self._act_cnt.sum())
            if (self._act_sum is not None and self._act_cnt.sum())
            else None
        )
        hz = self.horizons
        return {
            "chunks": self.n_chunks,
            "actions": int(self._act_n),
            "action_dim": self.action_dim,
            "horizon": {
                "min": min(hz) if hz else None,
                "max": max(hz) if hz else None,
                "mode": hz.most_common(1)[0][0] if hz else None,
                "histogram": {str(k): v for k, v in sorted(hz.items())},
            },
            "per_dim": per_dim,
            "saturation_frac": total,
            "non_finite": self.act_nonfinite,
            "out_of_range": self.act_out_of_range,
            "malformed_chunks": self.malformed_chunks,
        }

    def _usage_stats(self) -> dict[str, Any]:
        hist = self.usage_hist
        used_chunks = sum(v for k, v in hist.items() if k > 0)
        n_all = sum(hist.values())
        mean_used = (sum(k * v for k, v in hist.items()) / n_all) if n_all else None
        return {
            "chunks": n_all,
            "chunks_used": used_chunks,
            "chunks_unused": hist.get(0, 0),
            "mean_actions_used": mean_used,
            "mean_fraction_used": (self.usage_frac_sum / self.usage_frac_n)
            if self.usage_frac_n
            else None,
            "histogram": {str(k): v for k, v in sorted(hist.items())},
            "policy_steps": self.policy_steps,
            "timeout_hold_steps": self.hold_steps,
            "steps_referencing_unreceived_chunks": self.chunks_unknown_h,
        }

    def _rejections(self, episodes: list[dict]) -> dict[str, Any]:
        counters: dict[str, dict[str, float]] = {}
        reasons: dict[str, dict[str, str]] = {}
        for name, d in self.diag.items():
            for k, v in d["last"].items():
                kl = k.lower()
                if "latency" in kl:
                    continue
                if any(w in kl for w in _COUNTER_WORDS):
                    x = _number(v)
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
                name: int(d["levels"].get(2, 0))
                for name, d in self.diag.items()
                if d["levels"].get(2, 0)
            },
        }

    # ------------------------------------------------------------------ traces for plots
    def traces(self) -> dict[str, Any]:
        """Applied actions and effector positions of :attr:`sel_episode`."""
        steps = self.sel_steps
        A = self.action_dim or 0
        acts = np.full((len(steps), A), np.nan)
        src = []
        chunk_start = []
        for i, (_n, obs_stamp, ci, s, _r, _t) in enumerate(steps):
            src.append(s)
            pts = self.sel_chunks.get(obs_stamp)
            if s == "policy" and pts is not None and 0 <= ci < len(pts) and len(pts[ci]) == A:
                acts[i] = pts[ci]
            if ci == 0 and s == "policy":
                chunk_start.append(i)
        eff = np.array([e[1:] for e in sorted(self.sel_effector)], dtype=np.float64).reshape(-1, 3)
        return {
            "episode": self.sel_episode,
            "actions": acts,
            "source": src,
            "chunk_starts": chunk_start,
            "effector": eff,
            "rewards": np.array([s[4] for s in steps]),
        }


_LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}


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
