"""The backend-neutral node: everything both backends share (names, parameters, signals,
callback isolation, shutdown). Backends subclass `Node` and implement the `_b_*` hooks."""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
import traceback
import weakref
from typing import Any, Callable, NamedTuple

from . import params as P
from .args import ParamOverride, RosArgs, collect_overrides, parse_ros_args
from .names import (
    expand_topic_name,
    fully_qualified_node_name,
    normalize_namespace,
    remap_topic,
    validate_node_name,
)
from .params import ParameterError
from .qos import QoSProfile, as_qos


class MessageInfo(NamedTuple):
    """What a raw subscription callback gets besides the bytes."""

    recv_ns: int  # receive time, ns since the Unix epoch (wall clock)
    source_ns: int  # the publisher's source timestamp (ns since the epoch; 0 if unknown)


class _Declared(NamedTuple):
    type: str
    value: Any
    description: str
    read_only: bool = False
    min: Any = None  # inclusive bounds of an int/double (each element of an array)
    max: Any = None
    choices: tuple[Any, ...] | None = None  # the values a string/int may take
    default: Any = None


# rclpy's ParameterType.PARAMETER_INTEGER is an int64
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1

# A live-change callback: ``callback(new_value)`` returns None once the change has taken effect,
# or a one-line reason why it is refused (raising refuses with the exception's text).
ChangeCallback = Callable[[Any], 'str | None']


def value_problem(d: _Declared, value: Any) -> str | None:
    """Why ``value`` is not allowed for the parameter ``d`` (None: it is): doubles finite,
    ints within int64, numbers within [min, max], a string/int among ``choices``."""
    if value is None:
        return None
    items = value if d.type.endswith('[]') else [value]
    for x in items:
        if d.type.startswith('double') and not math.isfinite(x):
            return f'must be finite, got {x!r}'
        if d.type.startswith('int') and not INT64_MIN <= x <= INT64_MAX:
            return f'must fit in a 64-bit signed integer, got {x}'
        if d.min is not None and x < d.min or d.max is not None and x > d.max:
            return f'must be in {range_text(d._replace(choices=None))}, got {x!r}'
        if d.choices is not None and x not in d.choices:
            return f'must be one of {", ".join(map(repr, d.choices))}, got {x!r}'
    return None


def range_text(d: _Declared) -> str:
    """The allowed values of a parameter as a short text (for --help and docs)."""
    if d.choices is not None:
        return ' | '.join(map(str, d.choices))
    if d.min is None and d.max is None:
        return 'finite' if d.type.startswith('double') else ''
    # an int64's own limits are no bound a user chose: shown open
    lo_open = d.min is None or (isinstance(d.min, int) and d.min <= INT64_MIN)
    hi_open = d.max is None or (isinstance(d.max, int) and d.max >= INT64_MAX)
    lo = '-inf' if lo_open else f'{d.min:g}' if isinstance(d.min, float) else str(d.min)
    hi = 'inf' if hi_open else f'{d.max:g}' if isinstance(d.max, float) else str(d.max)
    return f'[{lo}, {hi}]'


# ---------------------------------------------------------------------------------------
# signals: one process-wide handler that ends every node's spin


_LIVE_NODES: 'weakref.WeakSet[Node]' = weakref.WeakSet()
_SIGNAL_STATE: dict[str, Any] = {'installed': False, 'previous': {}, 'received': None}


def _on_signal(signum: int, frame: Any) -> None:
    if _SIGNAL_STATE['received'] is not None:
        # a second signal while cleanup runs: give up on it, like rclpy does
        raise KeyboardInterrupt
    _SIGNAL_STATE['received'] = signum
    for node in list(_LIVE_NODES):
        node._signal_shutdown(signum)


def install_signal_handlers() -> bool:
    """SIGINT/SIGTERM end `spin()` of every node (which then returns normally, so the code
    after it -- e.g. a recorder finalising its file -- runs). A second signal raises
    KeyboardInterrupt. Only possible from the main thread; returns whether installed."""
    if _SIGNAL_STATE['installed']:
        return True
    if threading.current_thread() is not threading.main_thread():
        return False
    for sig in (signal.SIGINT, signal.SIGTERM):
        _SIGNAL_STATE['previous'][sig] = signal.getsignal(sig)
        signal.signal(sig, _on_signal)
    _SIGNAL_STATE['installed'] = True
    _SIGNAL_STATE['received'] = None
    return True


def _restore_signal_handlers() -> None:
    if not _SIGNAL_STATE['installed'] or threading.current_thread() is not threading.main_thread():
        return
    for sig, prev in _SIGNAL_STATE['previous'].items():
        try:
            signal.signal(sig, prev if prev is not None else signal.SIG_DFL)
        except (TypeError, ValueError):
            pass
    _SIGNAL_STATE['installed'] = False
    _SIGNAL_STATE['previous'] = {}


def signal_received() -> int | None:
    """The signal number that asked the nodes to stop, if any."""
    return _SIGNAL_STATE['received']


# ---------------------------------------------------------------------------------------


def _where(exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    if not tb:
        return ''
    fr = tb[-1]
    return f' at {os.path.basename(fr.filename)}:{fr.lineno}'


def _wait_until(count_fn: Callable[[], int], count: int, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while count_fn() < count:
        if time.monotonic() > end:
            return False
        time.sleep(0.01)
    return True


class PublisherBase:
    """What both backends' publishers share (each provides ``get_subscription_count``)."""

    def get_subscription_count(self) -> int:
        raise NotImplementedError

    def get_publisher_count(self) -> int | None:
        """Publishers of this topic in the graph, this one included (None: the backend cannot
        tell; the DDS fallback's writers see only their readers)."""
        return None

    def wait_for_subscribers(self, count: int = 1, timeout_s: float = 5.0) -> bool:
        return _wait_until(self.get_subscription_count, count, timeout_s)


class SubscriptionBase:
    """What both backends' subscriptions share (each provides ``get_publisher_count``)."""

    # samples published to this subscription that never reached it (SequenceGaps), or None where
    # the transport gives no sequence numbers (the DDS backend: Cyclone's sample info has none)
    lost: int | None = None

    def get_publisher_count(self) -> int:
        raise NotImplementedError

    def wait_for_publishers(self, count: int = 1, timeout_s: float = 5.0) -> bool:
        return _wait_until(self.get_publisher_count, count, timeout_s)


class SequenceGaps:
    """Samples a subscription never received, counted from the publishers' sequence numbers.

    A DDS writer numbers its samples 1, 2, 3, ...; a reliable reader gets them in that order.
    A sample that one of the history queues overwrote before this node took it (the writer's
    keep-last history, the reader's) or that rmw could not decode leaves a hole: ``see(seq)``
    of a sample after ``last`` adds ``seq - last - 1`` to ``lost``.

    rclpy's message info carries the sequence number but not the publisher's gid, so samples
    are sorted into *lanes*, one per publisher (``publishers()``: how many are matched). A
    sample continues the lane whose last number is the largest below its own; one that no lane
    can take starts a lane (a new or restarted publisher: numbers start again at 1), replacing
    the longest-idle lane when there are already as many as publishers.

    Exact for one publisher per topic. What is never counted: samples lost before the first one
    this subscription received from a publisher (they may as well have been published before it
    matched) and after the last one. With several publishers on one topic it is an estimate: once
    each has its lane, no loss counts none, but a real loss may be taken for a new lane (and not
    counted) or counted in the wrong lane, and a publisher the graph does not list yet may look
    like a loss of another. Read it as a lower bound then: on simulated streams of two
    publishers (5,000 samples each, bursts overwritten) it counts every loss and never more
    (``tests/faults/test_drop_accounting.py``); over DDS, losses before a publisher's first
    received sample or while the graph lists it late are not counted.
    """

    def __init__(self, publishers: Callable[[], int] | None = None, max_lanes: int = 64) -> None:
        self.lost = 0
        self.restarts = 0  # lanes started while every lane was in use
        self._lanes: list[list[float]] = []  # [last sequence number, monotonic time of it]
        self._publishers = publishers or (lambda: 1)
        self._max_lanes = max_lanes

    def see(self, seq: int) -> None:
        lanes = self._lanes
        best = None
        for lane in lanes:
            if lane[0] < seq and (best is None or lane[0] > best[0]):
                best = lane
        if best is not None and best[0] == seq - 1:  # the common case: nothing missing
            best[0], best[1] = seq, time.monotonic()
            return
        n = max(1, min(self._max_lanes, int(self._publishers())))
        if len(lanes) > n:  # publishers went away: keep the busiest lanes
            lanes.sort(key=lambda lane: lane[1])
            del lanes[: len(lanes) - n]
            if best is not None and best not in lanes:
                best = None
        if best is not None and len(lanes) >= n:
            self.lost += int(seq - best[0] - 1)
            best[0], best[1] = seq, time.monotonic()
            return
        if len(lanes) >= n:
            lanes.remove(min(lanes, key=lambda lane: lane[1]))
            self.restarts += 1
        lanes.append([seq, time.monotonic()])


class CallbackGuard:
    """Runs user callbacks; an exception is logged as one line (each kind of problem at most
    once a second per guard, with a count of the lines skipped) and the node keeps running."""

    def __init__(self, node: 'Node', what: str) -> None:
        self.node = node
        self.what = what
        self.errors = 0
        self._throttle: dict[str, list[float]] = {}  # kind -> [last time, skipped]

    def report(self, text: str, level: str = 'error', kind: str | None = None) -> None:
        """Log `what: text` at 'error' or 'warning'."""
        state = self._throttle.setdefault(kind or level, [-1e9, 0])
        now = time.monotonic()
        if now - state[0] < 1.0:
            state[1] += 1
            return
        extra = f' ({int(state[1])} similar lines skipped)' if state[1] else ''
        state[0], state[1] = now, 0
        getattr(self.node.get_logger(), level)(f'{self.what}: {text}{extra}')

    def call(self, fn: Callable[..., Any], *args: Any) -> None:
        try:
            fn(*args)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as e:  # noqa: BLE001
            self.errors += 1
            self.report(
                f'callback raised {type(e).__name__}: {e}{_where(e)}; continuing',
                'error',
                'callback',
            )


class Node:
    """A ROS 2 node on either backend. Create it with `laser_ros.comm.create_node`."""

    backend: str = '?'

    def __init__(
        self,
        default_name: str,
        argv: list[str] | None = None,
        namespace: str | None = None,
        handle_signals: bool = True,
    ) -> None:
        self._args: RosArgs = parse_ros_args(list(sys.argv if argv is None else argv))
        original = default_name
        self._name = validate_node_name(self._args.node_name_remap(original) or original)
        self._namespace = normalize_namespace(self._args.namespace_remap(original) or namespace)
        self._fqn = fully_qualified_node_name(self._namespace, self._name)
        self._overrides: dict[str, ParamOverride] = collect_overrides(
            self._args, self._name, self._fqn
        )
        self._declared: dict[str, _Declared] = {}
        self._change_callbacks: dict[str, ChangeCallback] = {}
        self._transition_callbacks: dict[str, Callable[[], Any]] = {}
        self._params_checked = False
        self._stop = threading.Event()
        self._closed = False
        self._hooks: list[Callable[[], Any]] = []
        self._signals = install_signal_handlers() if handle_signals else False
        _LIVE_NODES.add(self)

    # ---- identity

    @property
    def name(self) -> str:
        return self._name

    @property
    def namespace(self) -> str:
        return self._namespace

    @property
    def fully_qualified_name(self) -> str:
        return self._fqn

    @property
    def non_ros_args(self) -> list[str]:
        """argv without the ROS arguments (program name first)."""
        return list(self._args.non_ros_args)

    def _logger_name(self) -> str:
        return self._fqn.lstrip('/').replace('/', '.')

    def _initial_log_level(self) -> str:
        lv = self._args.log_levels
        return lv.get(self._logger_name(), lv.get(self._name, lv.get(None, 'info')))

    def resolve_topic_name(self, topic: str) -> str:
        """The absolute topic name after namespace expansion and `-r` remapping."""
        return remap_topic(topic, self._name, self._namespace, self._args.remaps)

    def expand_topic_name(self, topic: str) -> str:
        return expand_topic_name(topic, self._name, self._namespace)

    # ---- parameters

    def declare_parameter(
        self,
        name: str,
        default: Any = None,
        type: Any = None,
        description: str = '',
        *,
        read_only: bool = False,
        min: Any = None,
        max: Any = None,
        choices: Any = None,
    ) -> Any:
        """Declare a parameter and return its value: the last override from
        `--params-file`/`-p` for this node, else `default`. `type` is bool, int, float, str,
        list[float]... or 'bool'/'int'/'double'/'string'/'double[]'...; inferred from
        `default` when omitted. An override of the wrong type raises ParameterError (one
        line, naming the parameter and the expected type). ints are accepted for doubles.

        read_only: the value cannot change once the node runs (rclpy refuses a SetParameters
        of it). min/max: inclusive bounds of an int or double (each element of an array);
        choices: the values a string or int may take. Doubles must be finite, ints fit in
        int64; a value that breaks any of this raises ParameterError (one line) here. On
        rclpy all of it is in the ParameterDescriptor (`ros2 param describe`)."""
        if name in self._declared:
            raise ParameterError(f"parameter '{name}' of node '{self._fqn}' declared twice", name)
        try:
            ptype = P.normalize_type(type) if type is not None else P.type_of_value(default)
        except ValueError as e:
            raise TypeError(f'declare_parameter({name!r}): {e}') from None
        if ptype is None:
            raise TypeError(
                f'declare_parameter({name!r}): pass type= when the default is {default!r}'
            )
        if default is not None:
            try:
                default = P.coerce(default, ptype)
            except TypeError:
                raise TypeError(
                    f'declare_parameter({name!r}): default {default!r} is not a {ptype}'
                ) from None
        value = default
        ov = self._overrides.get(name)
        if ov is not None:
            v = ov.value
            if ptype == P.STRING and ov.raw is not None and not isinstance(v, str):
                v = ov.raw  # -p tag:=1.0 for a string parameter means the text '1.0'
            try:
                value = P.coerce(v, ptype)
            except TypeError:
                raise ParameterError(
                    f"parameter '{name}' of node '{self._fqn}' expects {ptype}, got "
                    f'{P.describe_value(v)} from {ov.source}',
                    name,
                ) from None
        d = _Declared(
            ptype,
            value,
            description,
            bool(read_only),
            min,
            max,
            tuple(choices) if choices is not None else None,
            default,
        )
        problem = value_problem(d, value)
        if problem is not None:
            where = f' (from {ov.source})' if ov is not None else ' (its default)'
            raise ParameterError(f"parameter '{name}' of node '{self._fqn}' {problem}{where}", name)
        self._declared[name] = d
        self._b_declare_parameter(name, ptype, value, description)
        return value

    def describe_parameter(self, name: str) -> _Declared:
        """What was declared: type, value, description, read_only, min, max, choices, default."""
        d = self._declared.get(name)
        if d is None:
            raise ParameterError(f"parameter '{name}' of node '{self._fqn}' is not declared", name)
        return d

    def on_parameter_change(self, name: str, callback: ChangeCallback) -> None:
        """Make the parameter `name` (declared, not read_only) changeable while the node runs:
        on a SetParameters of it (rclpy backend: `ros2 param set`), once its type, range and
        finiteness are checked, `callback(new_value)` runs in the node's thread (between two
        callbacks) and returns None when the change has taken effect, or a one-line reason to
        refuse it (SetParameters then answers successful=False with that reason and the value
        stays). Without a callback a set of a non-read-only parameter is refused too: nothing
        would apply it."""
        d = self.describe_parameter(name)
        if d.read_only:
            raise ValueError(f"parameter '{name}' is read_only: it cannot change at run time")
        self._change_callbacks[name] = callback

    def apply_parameter_change(self, name: str, value: Any) -> str | None:
        """Check and apply a run-time change of `name` (what a SetParameters does); returns
        None when applied, else the one-line reason it is refused. Logs either."""
        d = self._declared.get(name)
        if d is None:
            return f"parameter '{name}' is not declared"
        if d.read_only:
            return f"parameter '{name}' is read-only (it takes effect only at start-up)"
        try:
            v = P.coerce(value, d.type)
        except TypeError:
            return f"parameter '{name}' expects {d.type}, got {P.describe_value(value)}"
        reason = value_problem(d, v)
        if reason is not None:
            return f"parameter '{name}' {reason}"
        callback = self._change_callbacks.get(name)
        if callback is None:
            return f"parameter '{name}' has no live effect; restart the node with -p {name}:=..."
        if v == d.value:
            return None
        try:
            reason = callback(v)
        except Exception as e:  # noqa: BLE001  (a refusal, not a crash)
            reason = f'{type(e).__name__}: {e}'
        if reason:
            text = ' '.join(str(reason).split())
            self.get_logger().warning(f"parameter '{name}' := {v!r} refused: {text}")
            return text
        self._declared[name] = self._declared[name]._replace(value=v)
        self.get_logger().info(f"parameter '{name}' changed: {d.value!r} -> {v!r}")
        return None

    def get_parameter(self, name: str) -> Any:
        """The value of a declared parameter."""
        d = self._declared.get(name)
        if d is None:
            raise ParameterError(f"parameter '{name}' of node '{self._fqn}' is not declared", name)
        return d.value

    def has_parameter(self, name: str) -> bool:
        return name in self._declared

    def set_parameter(self, name: str, value: Any) -> None:
        d = self._declared.get(name)
        if d is None:
            raise ParameterError(f"parameter '{name}' of node '{self._fqn}' is not declared", name)
        try:
            v = P.coerce(value, d.type)
        except TypeError:
            raise ParameterError(
                f"parameter '{name}' of node '{self._fqn}' expects {d.type}, "
                f'got {P.describe_value(value)}',
                name,
            ) from None
        self._declared[name] = d._replace(value=v)
        self._b_set_parameter(name, d.type, v)

    @property
    def parameters(self) -> dict[str, Any]:
        """{name: value} of every declared parameter."""
        return {k: d.value for k, d in self._declared.items()}

    def parameter_types(self) -> dict[str, str]:
        return {k: d.type for k, d in self._declared.items()}

    def check_parameters(self) -> None:
        """Raise ParameterError for an override (`-p`, or a params-file entry naming this
        node) of a parameter the node never declared. Called by the first spin/spin_once."""
        self._params_checked = True
        for name, ov in self._overrides.items():
            if name in self._declared or ov.from_wildcard_file:
                continue
            known = ', '.join(f'{k} ({d.type})' for k, d in self._declared.items()) or 'none'
            raise ParameterError(
                f"unknown parameter '{name}' for node '{self._fqn}' (from "
                f'{ov.source}); declared: {known}',
                name,
            )

    # ---- lifecycle (managed nodes: `create_node(..., managed=True)`, rclpy backend)

    LIFECYCLE_TRANSITIONS = ('configure', 'activate', 'deactivate', 'cleanup', 'shutdown')

    @property
    def managed(self) -> bool:
        """Whether this is a lifecycle node (lifecycle_msgs ChangeState/GetState services)."""
        return False

    def lifecycle_state(self) -> str:
        """The lifecycle state's label ('unconfigured', 'inactive', 'active', 'finalized');
        'active' for a node that is not managed."""
        return 'active'

    def on_transition(self, transition: str, callback: Callable[[], 'str | None']) -> None:
        """Run `callback()` on a lifecycle transition ('configure', 'activate', 'deactivate',
        'cleanup', 'shutdown'); it returns None on success or a one-line reason for failing
        (the transition then fails and the state stays). After a successful 'shutdown' spin()
        returns."""
        if transition not in self.LIFECYCLE_TRANSITIONS:
            raise ValueError(
                f'unknown transition {transition!r}; use one of '
                f'{", ".join(self.LIFECYCLE_TRANSITIONS)}'
            )
        self._transition_callbacks[transition] = callback

    def _run_transition(self, transition: str) -> bool:
        """The backend calls this for each transition; False: it failed (logged, one line)."""
        callback = self._transition_callbacks.get(transition)
        reason = None
        if callback is not None:
            try:
                reason = callback()
            except Exception as e:  # noqa: BLE001  (a failed transition, not a dead node)
                reason = f'{type(e).__name__}: {e}{_where(e)}'
        if reason:
            self.get_logger().error(f'{transition} failed: {" ".join(str(reason).split())}')
            return False
        self.get_logger().info(f'lifecycle: {transition} done')
        if transition == 'shutdown':
            self.request_shutdown()
        return True

    def pump_subscriptions(self, timeout_s: float = 0.01) -> int:
        """From inside a callback that must wait (e.g. a parameter change loading a model):
        run the subscription callbacks that are ready, nothing else; returns how many ran."""
        return 0

    # ---- entities

    def create_publisher(
        self, msg_type: Any, topic: str, qos: QoSProfile | int | None = None
    ) -> Any:
        """A publisher with `.publish(msg)` (msg, or bytes = serialized CDR with header)."""
        return self._b_create_publisher(
            msg_type, topic, self.resolve_topic_name(topic), as_qos(qos)
        )

    def create_subscription(
        self,
        msg_type: Any,
        topic: str,
        callback: Callable[..., Any],
        qos: QoSProfile | int | None = None,
        *,
        raw: bool = False,
    ) -> Any:
        """`callback(msg)`; with raw=True `callback(data: bytes, info: MessageInfo)` where
        `data` is the CDR sample with its 4-byte header, as rosbag2 stores it."""
        return self._b_create_subscription(
            msg_type, topic, self.resolve_topic_name(topic), callback, as_qos(qos), raw
        )

    def create_service(self, srv_type: str, name: str, callback: Callable[[Any, Any], Any]) -> Any:
        """A service server `callback(request, response) -> response` ('pkg/srv/Type', e.g.
        'std_srvs/srv/Trigger'; `~/x` is private to the node). rclpy backend only: the DDS
        backend has no services and returns None (the caller says what is missing)."""
        return self._b_create_service(srv_type, name, callback)

    def create_timer(self, period_s: float, callback: Callable[[], Any]) -> Any:
        """Call `callback()` every `period_s` seconds (wall clock) while spinning."""
        if period_s <= 0:
            raise ValueError('timer period must be > 0')
        return self._b_create_timer(float(period_s), callback)

    # ---- time, logging

    def now_ns(self) -> int:
        """Wall-clock time, ns since the Unix epoch (as a ROS Time would carry it)."""
        return time.time_ns()

    def now_msg(self) -> Any:
        """now_ns() as a builtin_interfaces/msg/Time of this backend."""
        t = self.now_ns()
        return self.message_class('builtin_interfaces/msg/Time')(
            sec=t // 1_000_000_000, nanosec=t % 1_000_000_000
        )

    def message_class(self, type_name: Any) -> type:
        """The class of 'pkg/msg/Type' on this node's backend (as ``laser_ros.comm.msg_type``)."""
        raise NotImplementedError

    def get_logger(self) -> Any:
        raise NotImplementedError

    # ---- running

    def ok(self) -> bool:
        """False once shutdown was requested (signal, request_shutdown) or done."""
        return not self._stop.is_set() and not self._closed

    def spin_once(self, timeout_s: float = 0.1) -> int:
        """Wait up to timeout_s for work, run what is ready (callbacks, due timers); return
        the number of callbacks run."""
        if not self._params_checked:
            self.check_parameters()
        if self._closed:
            return 0
        return self._b_spin_once(max(0.0, float(timeout_s)))

    def spin(self, timeout_s: float | None = None) -> None:
        """Run callbacks until shutdown is requested (SIGINT/SIGTERM, request_shutdown()) or
        timeout_s passes. Returns normally; call shutdown() (or use `with node:`) after."""
        if not self._params_checked:
            self.check_parameters()
        end = None if timeout_s is None else time.monotonic() + timeout_s
        while self.ok():
            left = 0.1 if end is None else min(0.1, end - time.monotonic())
            if left <= 0:
                break
            self._b_spin_once(left)

    def request_shutdown(self) -> None:
        """Make spin() return (thread- and signal-safe)."""
        self._stop.set()
        self._b_wake()

    def _signal_shutdown(self, signum: int) -> None:
        try:
            self.get_logger().info(f'{signal.Signals(signum).name} received, shutting down')
        except Exception:  # noqa: BLE001
            pass
        self.request_shutdown()

    def on_shutdown(self, fn: Callable[[], Any]) -> None:
        """Run `fn()` in shutdown(), before the entities are destroyed (last added first)."""
        self._hooks.append(fn)

    def shutdown(self) -> None:
        """Run the on_shutdown hooks, destroy every entity. Idempotent."""
        if self._closed:
            return
        self._stop.set()
        for fn in reversed(self._hooks):
            try:
                fn()
            except Exception as e:  # noqa: BLE001
                self.get_logger().error(f'on_shutdown hook raised {type(e).__name__}: {e}')
        self._closed = True
        try:
            self._b_destroy()
        finally:
            _LIVE_NODES.discard(self)
            if not any(not n._closed for n in _LIVE_NODES):
                _restore_signal_handlers()

    def __enter__(self) -> 'Node':
        return self

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()

    # ---- backend hooks

    def _b_declare_parameter(self, name: str, ptype: str, value: Any, description: str) -> None:
        pass

    def _b_set_parameter(self, name: str, ptype: str, value: Any) -> None:
        pass

    # `topic` is the name as the node gave it, `resolved` after expansion and remapping
    def _b_create_publisher(self, msg_type: Any, topic: str, resolved: str, qos: QoSProfile) -> Any:
        raise NotImplementedError

    def _b_create_subscription(
        self,
        msg_type: Any,
        topic: str,
        resolved: str,
        callback: Callable[..., Any],
        qos: QoSProfile,
        raw: bool,
    ) -> Any:
        raise NotImplementedError

    def _b_create_timer(self, period_s: float, callback: Callable[[], Any]) -> Any:
        raise NotImplementedError

    def _b_create_service(
        self, srv_type: str, name: str, callback: Callable[[Any, Any], Any]
    ) -> Any:
        return None

    def _b_spin_once(self, timeout_s: float) -> int:
        raise NotImplementedError

    def _b_wake(self) -> None:
        pass

    def _b_destroy(self) -> None:
        pass
