"""mcap_recorder: record the topics of a run into a rosbag2 bag directory (MCAP storage).

    mcap_recorder --ros-args -p bag:=bags/my_run

Raw subscriptions (the CDR bytes exactly as received) on every topic of docs/topics.md (or the
``topics`` parameter), each with the contract's QoS (best-effort for ``/clock``,
transient-local for ``/sim/episode`` and ``/laser/action_chunk``), written by
``sim_bridge.bag.writer.BagWriter``: MCAP profile ros2, ``cdr`` messages, ``ros2msg`` schemas,
channel metadata ``offered_qos_profiles`` (the matched publishers' QoS) and ``topic_type_hash``,
``metadata.yaml`` version 9. ``log_time`` is the receive time (ns since the epoch),
``publish_time`` the message's ``header.stamp`` (sim time; ``/clock``: its time) or the receive
time for types without one.

Stopping. SIGINT/SIGTERM: the recorder stops taking new work, drains what DDS already
delivered, and finalises the bag (summary, footer, metadata.yaml, fsync); exit status 0. A
second signal closes it at once. SIGKILL (or a crash) loses at most the open chunk: fewer
than ``flush_every_n`` messages, together fewer than ``chunk_size`` bytes, all received in the
last ``1.1 * flush_every_s`` seconds (defaults: 1000 messages, 64 KiB, 0.25 s -> 0.275 s);
``laser-bag recover BAG`` rewrites what survived into a valid indexed bag (see sim_bridge/bag/).

Disk full (or any failed write): the recorder stops at once, with the bag closed complete and
indexed holding every message before the one that did not fit (or, where the disk cannot
reserve space ahead, cut back to its last complete chunk: ``laser-bag recover``), one line
``error: ...`` on stderr (what is in the bag and what was not recorded) and exit status 1.

Transient-local history. ``/sim/episode``'s is kept: a late recorder still has the summaries
of episodes it did not see. ``/laser/action_chunk`` is transient-local so that the chunks a
(re)started policy node sends before this recorder discovers it (the bridge may match it
first) are delivered on match, not lost; of that history, the chunks published before the
recording started (source timestamp earlier) are dropped: they answer observations this bag
does not have.

stdout: ``RECORDING <bag dir>`` once subscribed, ``BAG <bag dir> <messages>`` once closed.

Parameters (``mcap_recorder --help``): all read-only (nothing can change while a bag is open: a
SetParameters is refused); numbers checked for finiteness and range, ``compression`` against its
choices and every topic's type before the bag directory is created: one ``error:`` line, exit 1.
"""

from __future__ import annotations

import signal
import struct
import sys
import time
from datetime import datetime
from pathlib import Path
from typing import Any

from laser_ros.comm import (
    BEST_EFFORT,
    RELIABLE,
    TRANSIENT_LOCAL,
    VOLATILE,
    QoSProfile,
    create_node,
    msg_type,
    offered_qos_profiles_yaml,
)
from laser_ros.topics import LATCHED_TOPICS, TOPICS
from sim_bridge.bag.writer import BagWriteError
from sim_bridge.node_params import Param, command_line_manners, declare_checked

# docs/topics.md: topic -> (type, reliability, durability, depth)
CONTRACT: dict[str, tuple[str, str, str, int]] = {
    name: (t.type_name, t.qos.reliability, t.qos.durability, t.qos.depth)
    for name, t in TOPICS.items()
}
# the recorder's readers keep more than the writers: a burst must not overflow them
READER_DEPTH = 1000

# Nothing here can change while a bag is open: every parameter is read-only (a SetParameters
# is refused); each number is checked at start-up, before the bag directory is created.
PARAMETERS: dict[str, Param] = {
    'bag': Param('', str, 'bag directory to create (default: <bags_dir>/rollout_<date-time>)'),
    'bags_dir': Param('bags', str, 'where the default bag directory goes'),
    'topics': Param(
        [],
        'string[]',
        'topics: "name" (a docs/topics.md topic) or "name:pkg/msg/Type"; empty: all of topics.md',
    ),
    'chunk_size': Param(
        64 * 1024, int, 'MCAP chunk size in bytes (bounds the SIGKILL loss)', 1, 1 << 30
    ),
    'flush_every_s': Param(
        0.25, float, 'write the open chunk out when its oldest message is this old', 0.001, 3600.0
    ),
    'flush_every_n': Param(
        1000, int, 'write the open chunk out at this many messages', 1, 10_000_000
    ),
    'compression': Param('none', str, 'chunk compression', choices=('none', 'zstd', 'lz4')),
    'fsync': Param(False, bool, 'fsync after every periodic flush (power-loss safety, slower)'),
}


def default_bag_dir(bags_dir: str | Path = 'bags', prefix: str = 'rollout') -> Path:
    """``<bags_dir>/<prefix>_YYYY_MM_DD-HH_MM_SS`` (rosbag2's naming), made unique."""
    base = Path(bags_dir) / f'{prefix}_{datetime.now().strftime("%Y_%m_%d-%H_%M_%S")}'
    p, i = base, 2
    while p.exists():
        p = base.with_name(f'{base.name}_{i}')
        i += 1
    return p


def _stamp_reader(type_name: str):
    """A function CDR bytes -> the ns of the leading header.stamp / Time, or None."""
    from laser_ros import msgs

    try:
        first = msgs.get_spec(type_name).fields[0][1].base
    except Exception:  # noqa: BLE001  (unknown type: no stamp)
        return None
    if first not in ('std_msgs/msg/Header', 'builtin_interfaces/msg/Time'):
        return None

    def read(data: bytes) -> int | None:
        if len(data) < 12:
            return None
        fmt = '<iI' if data[1] & 1 else '>iI'
        sec, nsec = struct.unpack_from(fmt, data, 4)
        return sec * 1_000_000_000 + nsec if sec >= 0 else None

    return read


def parse_topics(entries: list[str]) -> dict[str, tuple[str, str, str, int]]:
    if not entries:
        return dict(CONTRACT)
    out = {}
    for e in entries:
        name, _, typ = e.partition(':')
        name = name.strip()
        if typ:
            base = CONTRACT.get(name, (typ, RELIABLE, VOLATILE, 10))
            out[name] = (typ.strip(),) + base[1:]
        elif name in CONTRACT:
            out[name] = CONTRACT[name]
        else:
            raise SystemExit(
                f"error: topic {name!r} is not in docs/topics.md: give its type "
                f"as '{name}:pkg/msg/Type'"
            )
    for name, (typ, *_rest) in out.items():
        try:
            msg_type(typ)
        except Exception as e:  # noqa: BLE001  (unknown or uninstalled type: one line)
            raise SystemExit(
                f'error: topic {name!r}: cannot record type {typ!r}: {" ".join(str(e).split())}'
            ) from None
    return out


class Recorder:
    def __init__(self, node: Any, params: dict[str, Any]) -> None:
        from sim_bridge.bag.writer import BagWriter

        self.node = node
        self.log = node.get_logger()
        self.topics = parse_topics(list(params['topics']))  # before the bag exists
        bag = params['bag'] or str(default_bag_dir(params['bags_dir']))
        comp = params['compression']
        try:
            self.writer = BagWriter(
                bag,
                chunk_size=params['chunk_size'],
                flush_every_s=params['flush_every_s'],
                flush_every_n=params['flush_every_n'],
                compression=None if comp in ('', 'none') else comp,
                fsync=params['fsync'],
                custom_data={'recorder': 'mcap_recorder (laser-ros)'},
            )
        except (FileExistsError, ValueError, OSError) as e:
            raise SystemExit(f'error: cannot create bag {bag}: {e}') from None
        self.path = self.writer.path
        self.error: Exception | None = None  # the write failure that stopped the recording
        self.subs: dict[str, Any] = {}
        self.channels: dict[str, int] = {}
        # samples of transient-local history published before this (ns since the epoch) are
        # not part of the recording, except on LATCHED_TOPICS (/sim/episode's summaries)
        self.start_ns = time.time_ns()
        self.skipped_history: dict[str, int] = {}
        for topic, (typ, rel, dur, depth) in self.topics.items():
            latched = dur == TRANSIENT_LOCAL and topic in LATCHED_TOPICS
            qos = QoSProfile(
                depth=max(depth, 100 if rel == BEST_EFFORT or latched else READER_DEPTH),
                reliability=rel,
                durability=dur,
            )
            skip_before = self.start_ns if dur == TRANSIENT_LOCAL and not latched else None
            self.subs[topic] = node.create_subscription(
                typ, topic, self._callback(topic, typ, skip_before), qos, raw=True
            )

    def _callback(self, topic: str, typ: str, skip_before: int | None):
        stamp_of = _stamp_reader(typ)
        writer = self.writer
        state: dict[str, Any] = {'cid': None}
        skipped = self.skipped_history

        def on_raw(data: bytes, info: Any) -> None:
            if skip_before is not None and 0 < info.source_ns < skip_before:
                skipped[topic] = skipped.get(topic, 0) + 1  # history from before the recording
                return
            try:  # (after a failure, every write raises it again and counts one refused)
                cid = state['cid']
                if cid is None:
                    cid = state['cid'] = self._add(topic, typ)
                pub = stamp_of(data) if stamp_of is not None else None
                writer.write(cid, data, info.recv_ns, pub if pub is not None else info.recv_ns)
            except BagWriteError as e:  # disk full: the writer closed the bag; stop recording
                if self.error is None:
                    self.error = e
                    self.node.request_shutdown()

        return on_raw

    def _add(self, topic: str, typ: str) -> int:
        sub = self.subs[topic]
        try:
            offered = sub.offered_qos_profiles()
        except Exception:  # noqa: BLE001
            offered = []
        qos_yaml = offered_qos_profiles_yaml(offered) if offered else None  # None: topics.md's
        cid = self.writer.add_topic(sub.topic_name, typ, qos_yaml)
        self.channels[topic] = cid
        return cid

    def close(self) -> None:
        try:
            self.writer.close()
        except BagWriteError as e:  # the close itself did not fit (no reserve on this disk)
            self.error = self.error or e


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    command_line_manners('mcap_recorder', __doc__, PARAMETERS, argv)  # --help exits 0
    node = create_node('mcap_recorder', argv=argv, handle_signals=False)
    stop: dict[str, Any] = {'signal': None, 'count': 0}

    def on_signal(signum: int, frame: Any) -> None:
        stop['count'] += 1  # a second signal skips the drain: close now
        if stop['signal'] is None:
            stop['signal'] = signum

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    rec = None
    try:
        params = declare_checked(node, PARAMETERS)
        node.check_parameters()
        rec = Recorder(node, params)
        node.get_logger().info(f'recording {len(rec.topics)} topics into {rec.path}')
        print(f'RECORDING {rec.path}', flush=True)
        while stop['signal'] is None and node.ok():
            node.spin_once(0.1)
        if stop['signal'] is not None:
            node.get_logger().info(
                f'{signal.Signals(stop["signal"]).name} received: draining, closing the bag'
            )
        # take what DDS already delivered: until 0.2 s without a sample (at most 3 s)
        end = time.monotonic() + 3.0
        quiet_since = time.monotonic()
        while (
            rec.error is None
            and time.monotonic() < end
            and time.monotonic() - quiet_since < 0.2
            and stop['count'] < 2
        ):
            if node.spin_once(0.05):
                quiet_since = time.monotonic()
    finally:
        if rec is not None:
            rec.close()
            counts = rec.writer.counts
            node.get_logger().info(
                f'bag {rec.path} closed: {rec.writer.message_count} messages ('
                + ', '.join(f'{t} {n}' for t, n in sorted(counts.items()))
                + ')'
            )
            if rec.skipped_history:
                node.get_logger().info(
                    'not recorded, published before the recording started (transient-local '
                    'history): '
                    + ', '.join(f'{t} {n}' for t, n in sorted(rec.skipped_history.items()))
                )
            print(f'BAG {rec.path} {rec.writer.message_count}', flush=True)
        node.shutdown()
    if rec is not None and rec.error is not None:
        print(f'error: {rec.error}', file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
