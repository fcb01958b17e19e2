"""DDS backend: ROS 2 wire-compatible nodes on Cyclone DDS (PyPI `cyclonedds`), no ROS needed.

What makes it ROS 2 on the wire (docs/ros.md, "Backends"):
* topic `/a/b` is DDS topic `rt/a/b`; type `pkg/msg/T` is `pkg::msg::dds_::T_`;
* samples are XCDR1 (DataRepresentation XCDR1 on every reader and writer), encoded and
  decoded by `laser_ros.msgs` (rosbags' ROS2_JAZZY typestore and CDR codec);
* reliability, durability and history are always set explicitly from the QoSProfile;
* endpoints carry USER_DATA `typehash=RIHS01_<hash>;`, the participant `enclave=/;`;
* each node's participant publishes `ros_discovery_info` (ParticipantEntitiesInfo, reliable,
  transient-local, keep-last 1), so `ros2 node list` on a Jazzy host lists our nodes.

Network: with CYCLONEDDS_URI set, Cyclone uses it. Otherwise, unless
ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET, the domain is configured loopback-only (127.0.0.1,
no multicast, unicast discovery of local participants): nothing leaves the machine.
Domain id: ROS_DOMAIN_ID (default 0).
"""

from __future__ import annotations

import os
import threading
import time
from typing import Any, Callable

from cyclonedds.core import (
    GuardCondition,
    InstanceState,
    ReadCondition,
    SampleState,
    ViewState,
    WaitSet,
)
from cyclonedds.domain import Domain, DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy, Qos
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

from laser_ros import msgs
from laser_ros.msgs import DeserializationError, normalize_type_name, rihs01, type_name_of

from ._dds_types import idl_type
from .log import Logger
from .node import CallbackGuard, MessageInfo, Node, PublisherBase, SubscriptionBase
from .qos import (
    BEST_EFFORT,
    KEEP_ALL,
    KEEP_LAST,
    RELIABLE,
    TRANSIENT_LOCAL,
    VOLATILE,
    QoSProfile,
)

try:  # the raw sample path of cyclonedds-python (pinned version); DataWriter.write/take use it
    from cyclonedds._clayer import ddspy_take, ddspy_write
except ImportError:  # pragma: no cover
    raise ImportError('laser_ros DDS backend needs cyclonedds-python with _clayer.ddspy_take')

_ANY = SampleState.Any | ViewState.Any | InstanceState.Any
_TAKE_BATCH = 64
DISCOVERY_TOPIC = 'ros_discovery_info'
DISCOVERY_TYPE = 'rmw_dds_common/msg/ParticipantEntitiesInfo'


def loopback_config_xml(max_participants: int = 32) -> str:
    """Cyclone configuration: loopback only, no multicast, unicast discovery on 127.0.0.1."""
    return (
        '<CycloneDDS xmlns="https://cdds.io/config"><Domain Id="any">'
        '<General><Interfaces><NetworkInterface address="127.0.0.1"/></Interfaces>'
        '<AllowMulticast>false</AllowMulticast></General>'
        '<Discovery><ParticipantIndex>auto</ParticipantIndex>'
        f'<MaxAutoParticipantIndex>{int(max_participants)}</MaxAutoParticipantIndex>'
        '<Peers><Peer address="127.0.0.1"/></Peers></Discovery>'
        '</Domain></CycloneDDS>'
    )


def domain_id_from_env() -> int:
    text = os.environ.get('ROS_DOMAIN_ID', '').strip()
    if not text:
        return 0
    try:
        v = int(text)
    except ValueError:
        raise ValueError(f'ROS_DOMAIN_ID={text!r} is not an integer') from None
    if not 0 <= v <= 232:
        raise ValueError(f'ROS_DOMAIN_ID={v} out of range 0..232')
    return v


_DOMAINS: dict[int, Any] = {}
_DOMAIN_LOCK = threading.Lock()


def network_mode() -> str:
    if os.environ.get('CYCLONEDDS_URI', '').strip():
        return 'CYCLONEDDS_URI'
    rng = os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', '').strip().upper()
    if rng == 'SUBNET':
        return 'subnet'
    return 'loopback'


def _ensure_domain(domain_id: int) -> None:
    with _DOMAIN_LOCK:
        if domain_id in _DOMAINS:
            return
        if network_mode() == 'loopback':
            _DOMAINS[domain_id] = Domain(domain_id, loopback_config_xml())
        else:
            _DOMAINS[domain_id] = None


def _entity_qos(qos: QoSProfile, type_name: str | None) -> Qos:
    policies: list[Any] = [
        Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1))
        if qos.reliability == RELIABLE
        else Policy.Reliability.BestEffort,
        Policy.Durability.TransientLocal
        if qos.durability == TRANSIENT_LOCAL
        else Policy.Durability.Volatile,
        Policy.History.KeepLast(int(qos.depth))
        if qos.history == KEEP_LAST
        else Policy.History.KeepAll,
        Policy.DataRepresentation(use_cdrv0_representation=True),
    ]
    if qos.durability == TRANSIENT_LOCAL:
        # Cyclone serves late joiners from the durability-service history (default depth 1);
        # rmw_cyclonedds sets it to the topic's history, and so do we
        policies.append(
            Policy.DurabilityService(
                cleanup_delay=0,
                history=policies[2],
                max_samples=-1,
                max_instances=-1,
                max_samples_per_instance=-1,
            )
        )
    if type_name:
        policies.append(Policy.Userdata(f'typehash={rihs01(type_name)};'.encode()))
    return Qos(*policies)


def qos_from_dds(q: Any) -> QoSProfile:
    """Our QoSProfile from a cyclonedds Qos (e.g. a matched publisher's)."""

    def get(policy: Any) -> Any:
        try:
            return q[policy]
        except (KeyError, ValueError, TypeError):
            return None

    rel = get(Policy.Reliability)
    dur = get(Policy.Durability)
    his = get(Policy.History)
    reliability = BEST_EFFORT if rel is Policy.Reliability.BestEffort else RELIABLE
    durability = TRANSIENT_LOCAL if dur is Policy.Durability.TransientLocal else VOLATILE
    if isinstance(his, Policy.History.KeepLast):
        return QoSProfile(depth=max(1, his.depth), reliability=reliability, durability=durability)
    if his is Policy.History.KeepAll:
        return QoSProfile(depth=0, reliability=reliability, durability=durability, history=KEEP_ALL)
    return QoSProfile(depth=1, reliability=reliability, durability=durability)


def _pad4(data: bytes) -> bytes:
    r = len(data) & 3
    return data + b'\x00' * (4 - r) if r else data


class DdsPublisher(PublisherBase):
    def __init__(self, node: 'DdsNode', type_name: str, topic: str, qos: QoSProfile) -> None:
        self.node = node
        self.type_name = type_name
        self.topic_name = topic
        self.qos = qos
        self._writer = DataWriter(
            node._dp, node._topic(topic, type_name), qos=_entity_qos(qos, type_name)
        )
        self._ref = self._writer._ref
        self.gid = self._writer.guid.bytes

    def publish(self, msg: Any) -> None:
        """Publish a message (of this publisher's type), or bytes (= publish_raw)."""
        if isinstance(msg, (bytes, bytearray, memoryview)):
            self.publish_raw(msg)
            return
        t = type_name_of(msg)
        if t is not None and t != self.type_name:
            raise TypeError(f'publisher on {self.topic_name} ({self.type_name}) given a {t}')
        self._write(msgs.serialize(msg, self.type_name))

    def publish_raw(self, data: bytes | bytearray | memoryview) -> None:
        """Publish an already serialized sample (CDR with its 4-byte header)."""
        self._write(bytes(data))

    def _write(self, data: bytes) -> None:
        ret = ddspy_write(self._ref, _pad4(data))
        if ret < 0:
            raise RuntimeError(
                f'DDS write on {self.topic_name} failed (retcode {ret}): '
                'the sample is not a valid encoding of the topic type or the '
                'writer timed out'
            )

    def get_subscription_count(self) -> int:
        return len(self._writer.get_matched_subscriptions())

    def wait_for_acks(self, timeout_s: float = 5.0) -> bool:
        """Block until every matched reliable subscriber acknowledged what was published;
        False on a timeout."""
        try:
            return bool(self._writer.wait_for_acks(duration(seconds=timeout_s)))
        except AttributeError:
            # cyclonedds-python 11.0.1 raises AttributeError (it looks up a missing
            # Exception.DDS_RETCODE_TIMEOUT) instead of returning on a timeout, e.g. while a
            # matched reader's killed process has not yet expired.
            return False

    def destroy(self) -> None:
        self.node._remove(self)


class DdsSubscription(SubscriptionBase):
    def __init__(
        self,
        node: 'DdsNode',
        type_name: str,
        topic: str,
        callback: Callable[..., Any],
        qos: QoSProfile,
        raw: bool,
    ) -> None:
        self.node = node
        self.type_name = type_name
        self.topic_name = topic
        self.qos = qos
        self.raw = raw
        self.callback = callback
        self._reader = DataReader(
            node._dp, node._topic(topic, type_name), qos=_entity_qos(qos, type_name)
        )
        self._ref = self._reader._ref
        self._cond = ReadCondition(self._reader, _ANY)
        self.gid = self._reader.guid.bytes
        self.guard = CallbackGuard(node, f'subscription {topic} [{type_name}]')
        self.malformed = 0  # samples dropped because they did not decode
        self.oversized = 0  # samples dropped unread because they exceed max_sample_bytes
        self.max_sample_bytes = 0  # 0: no limit; else larger samples are dropped before decoding
        self.last_drop_reason = ''
        self.received = 0

    @property
    def callback_errors(self) -> int:
        return self.guard.errors

    def _drain(self) -> int:
        n = 0
        while True:
            samples = ddspy_take(self._ref, _ANY, _TAKE_BATCH)
            if isinstance(samples, int):
                self.guard.report(f'take failed (retcode {samples})')
                return n
            for data, info in samples:
                if not info.valid_data:
                    continue
                self.received += 1
                n += 1
                if self.raw:
                    self.guard.call(
                        self.callback, data, MessageInfo(time.time_ns(), int(info.source_timestamp))
                    )
                    continue
                if self.max_sample_bytes and len(data) > self.max_sample_bytes:
                    # never decode a hostile sample: decoding
                    # 10M floats grew the node's RSS for good
                    self.oversized += 1
                    self.last_drop_reason = (
                        f'dropped an oversized sample ({len(data)} bytes > {self.max_sample_bytes})'
                    )
                    self.guard.report(self.last_drop_reason, 'warning', 'oversized')
                    continue
                try:
                    msg = msgs.deserialize(data, self.type_name)
                except DeserializationError as e:
                    self.malformed += 1
                    self.last_drop_reason = f'dropped a malformed sample ({len(data)} bytes): {e}'
                    self.guard.report(self.last_drop_reason, 'warning', 'malformed')
                    continue
                self.guard.call(self.callback, msg)
            if len(samples) < _TAKE_BATCH or not self.node.ok():
                return n

    def get_publisher_count(self) -> int:
        return len(self._reader.get_matched_publications())

    def offered_qos_profiles(self) -> list[QoSProfile]:
        """The QoS of the publishers currently matched (for rosbag2's offered_qos_profiles)."""
        out = []
        for h in self._reader.get_matched_publications():
            try:
                ep = self._reader.get_matched_publication_data(h)
            except Exception:  # noqa: BLE001, S112 - the publication left between list and lookup
                continue
            if ep is not None:
                out.append(qos_from_dds(ep.qos))
        return out

    def destroy(self) -> None:
        self.node._remove(self)


class DdsTimer:
    def __init__(self, node: 'DdsNode', period_s: float, callback: Callable[[], Any]) -> None:
        self.node = node
        self.period_s = period_s
        self.callback = callback
        self.next_s = time.monotonic() + period_s
        self.canceled = False
        self.guard = CallbackGuard(node, f'timer ({period_s:g} s)')

    def cancel(self) -> None:
        self.canceled = True

    def reset(self) -> None:
        self.canceled = False
        self.next_s = time.monotonic() + self.period_s

    def is_canceled(self) -> bool:
        return self.canceled

    def destroy(self) -> None:
        self.cancel()
        self.node._remove(self)


class DdsNode(Node):
    backend = 'dds'

    def __init__(
        self,
        default_name: str,
        argv: list[str] | None = None,
        namespace: str | None = None,
        handle_signals: bool = True,
    ) -> None:
        super().__init__(default_name, argv, namespace, handle_signals)
        self._logger = Logger(self._logger_name(), self._initial_log_level())
        self.domain_id = domain_id_from_env()
        _ensure_domain(self.domain_id)
        enclave = self._args.enclave or '/'
        self._dp = DomainParticipant(
            self.domain_id, qos=Qos(Policy.Userdata(f'enclave={enclave};'.encode()))
        )
        self._topics: dict[str, Topic] = {}
        self._pubs: list[DdsPublisher] = []
        self._subs: list[DdsSubscription] = []
        self._timers: list[DdsTimer] = []
        self._ws = WaitSet(self._dp)
        self._guard = GuardCondition(self._dp)
        self._ws.attach(self._guard)
        self._lock = threading.RLock()
        self._info_writer = DataWriter(
            self._dp,
            Topic(self._dp, DISCOVERY_TOPIC, idl_type(DISCOVERY_TYPE)),
            qos=_entity_qos(QoSProfile(depth=1, durability=TRANSIENT_LOCAL), DISCOVERY_TYPE),
        )
        self._publish_graph()

    def message_class(self, type_name: Any) -> type:
        return msgs.get_class(type_name)

    def get_logger(self) -> Logger:
        return self._logger

    # ---- graph

    def _topic(self, name: str, type_name: str) -> Topic:
        dds_name = 'rt' + name
        t = self._topics.get(dds_name)
        if t is None:
            t = self._topics[dds_name] = Topic(self._dp, dds_name, idl_type(type_name))
        elif t.data_type is not idl_type(type_name):
            raise TypeError(f'topic {name} already used with another type in this node')
        return t

    def _publish_graph(self) -> None:
        Gid = msgs.get_class('rmw_dds_common/msg/Gid')
        info = msgs.get_class('rmw_dds_common/msg/NodeEntitiesInfo')(
            node_namespace=self._namespace,
            node_name=self._name,
            reader_gid_seq=[Gid(data=s.gid) for s in self._subs],
            writer_gid_seq=[Gid(data=p.gid) for p in self._pubs],
        )
        sample = msgs.get_class(DISCOVERY_TYPE)(
            gid=Gid(data=self._dp.guid.bytes), node_entities_info_seq=[info]
        )
        ddspy_write(self._info_writer._ref, _pad4(msgs.serialize(sample, DISCOVERY_TYPE)))

    # ---- entities

    def _b_create_publisher(
        self, msg_type: Any, topic: str, resolved: str, qos: QoSProfile
    ) -> DdsPublisher:
        with self._lock:
            pub = DdsPublisher(self, normalize_type_name(msg_type), resolved, qos)
            self._pubs.append(pub)
            self._publish_graph()
        return pub

    def _b_create_subscription(
        self,
        msg_type: Any,
        topic: str,
        resolved: str,
        callback: Callable[..., Any],
        qos: QoSProfile,
        raw: bool,
    ) -> DdsSubscription:
        with self._lock:
            sub = DdsSubscription(self, normalize_type_name(msg_type), resolved, callback, qos, raw)
            self._subs.append(sub)
            self._ws.attach(sub._cond)
            self._publish_graph()
        return sub

    def _b_create_timer(self, period_s: float, callback: Callable[[], Any]) -> DdsTimer:
        t = DdsTimer(self, period_s, callback)
        with self._lock:
            self._timers.append(t)
        self._b_wake()
        return t

    def _remove(self, ent: Any) -> None:
        with self._lock:
            if isinstance(ent, DdsSubscription) and ent in self._subs:
                self._subs.remove(ent)
                try:
                    self._ws.detach(ent._cond)
                except Exception:  # noqa: BLE001
                    pass
                ent._cond = None
                ent._reader = None
                self._publish_graph()
            elif isinstance(ent, DdsPublisher) and ent in self._pubs:
                self._pubs.remove(ent)
                ent._writer = None
                self._publish_graph()
            elif isinstance(ent, DdsTimer) and ent in self._timers:
                self._timers.remove(ent)

    # ---- executor

    def _b_wake(self) -> None:
        try:
            self._guard.set(True)
        except Exception:  # noqa: BLE001
            pass

    def _b_spin_once(self, timeout_s: float) -> int:
        now = time.monotonic()
        end = now + timeout_s
        timers = [t for t in self._timers if not t.canceled]
        wake = min([end] + [t.next_s for t in timers])
        # cap each wait: Python signal handlers only run between waits
        wait = min(max(0.0, wake - now), 0.1)
        self._ws.wait(int(wait * 1e9))
        self._guard.set(False)
        n = 0
        for sub in list(self._subs):
            if self._stop.is_set():
                break
            n += sub._drain()
        now = time.monotonic()
        for t in timers:
            if t.canceled or now < t.next_s or self._stop.is_set():
                continue
            t.next_s += t.period_s
            if t.next_s <= now:  # missed periods are skipped, like rcl timers
                t.next_s = now + t.period_s
            t.guard.call(t.callback)
            n += 1
        return n

    def _b_destroy(self) -> None:
        with self._lock:
            self._subs.clear()
            self._pubs.clear()
            self._timers.clear()
            dp, self._dp = self._dp, None
            self._ws = None
            self._info_writer = None
            self._topics.clear()
        if dp is not None:  # deleting the participant deletes every child entity in Cyclone
            from cyclonedds.core import Entity

            ref = dp._ref
            Entity._entities.pop(ref, None)
            try:
                dp._delete(ref)
            except Exception:  # noqa: BLE001
                pass
