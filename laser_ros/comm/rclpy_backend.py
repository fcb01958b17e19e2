"""rclpy backend: a thin adapter over real rclpy (ROS 2 Jazzy), mirroring the DDS backend.

* rclpy is initialised once, without its signal handlers (ours end spin() cleanly, as on the
  DDS backend) and without global arguments; each node gets its own `--ros-args` tokens as
  `cli_args`, so rcl itself applies remaps, `__ns`, `__node` (authoritative on a ROS host).
* Parameter values are resolved and type-checked by the shared code in `node.py` (same
  errors as on the DDS backend), then declared in rclpy with that value
  (`ignore_override=True`), so `ros2 param get` shows them.
* Callbacks run through the same guard: an exception is logged as one line and spinning
  goes on; an error from the executor (e.g. a sample rmw could not deserialise) likewise.
* Message classes are rclpy's (`std_msgs.msg.String`...), from `laser_ros.comm.msg_type`.

This module is imported only when rclpy is selected; nothing else imports rclpy.
"""

from __future__ import annotations

import atexit
import importlib
import math
import os
import time
from typing import Any, Callable

from laser_ros.msgs import normalize_type_name

from . import params as P
from .args import ArgumentError
from .node import (
    INT64_MAX,
    INT64_MIN,
    CallbackGuard,
    MessageInfo,
    Node,
    PublisherBase,
    SequenceGaps,
    SubscriptionBase,
)
from .qos import BEST_EFFORT, KEEP_ALL, RELIABLE, TRANSIENT_LOCAL, VOLATILE, QoSProfile

_STATE: dict[str, Any] = {'probed': None}


def probe() -> tuple[bool, str]:
    """(True, '') if rclpy imports *and* initialises here; else (False, reason)."""
    if _STATE['probed'] is not None:
        return _STATE['probed']
    try:
        import rclpy
    except Exception as e:  # noqa: BLE001  (ImportError, or a broken install)
        _STATE['probed'] = (False, f'import rclpy failed ({type(e).__name__}: {e})')
        return _STATE['probed']
    try:
        if not rclpy.ok():
            try:
                from rclpy.signals import SignalHandlerOptions

                rclpy.init(args=['laser_ros'], signal_handler_options=SignalHandlerOptions.NO)
            except ImportError:
                rclpy.init(args=['laser_ros'])
            atexit.register(_atexit_shutdown)
    except Exception as e:  # noqa: BLE001  (e.g. rclpy-intellisense: no C extension)
        _STATE['probed'] = (False, f'rclpy.init() failed ({type(e).__name__}: {e})')
        return _STATE['probed']
    _STATE['probed'] = (True, '')
    return _STATE['probed']


def _atexit_shutdown() -> None:
    try:
        import rclpy

        rclpy.try_shutdown()
    except Exception:  # noqa: BLE001
        pass


def msg_class(type_name: Any) -> type:
    """rclpy's generated class for 'pkg/msg/Type'."""
    if isinstance(type_name, type):
        return type_name
    pkg, sub, base = normalize_type_name(type_name).split('/')
    try:
        module = importlib.import_module(f'{pkg}.{sub}')
        return getattr(module, base)
    except (ImportError, AttributeError):
        raise ImportError(
            f'{pkg}/{sub}/{base} not found: install ros-jazzy-{pkg.replace("_", "-")}'
        ) from None


# The private rclpy internals RclpyNode._wait_exact relies on (rclpy 7.1, ROS 2 Jazzy); a node
# on an rclpy that lacks any of them spins with the stock executor instead (one warning line).
WAITSET_METHODS = (
    'clear_entities',
    'add_subscription',
    'add_timer',
    'add_guard_condition',
    'add_client',
    'add_service',
    'wait',
    'get_ready_entities',
)
SUBSCRIPTION_ATTRIBUTES = ('_callback_type', 'msg_type', 'raw', 'callback', 'handle')
WAITABLE_METHODS = ('get_num_entities', 'add_to_wait_set', 'is_ready')
NODE_ENTITY_LISTS = ('subscriptions', 'timers', 'clients', 'services', 'guards', 'waitables')


def exact_wait_missing(rnode: Any, executor: Any) -> list[str]:
    """The internals of the exact-entity wait that this rclpy, ``rnode`` (an rclpy Node) or
    ``executor`` (its SingleThreadedExecutor) lack; [] when every one is there."""
    try:
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.subscription import Subscription
    except ImportError as e:
        return [f'rclpy.impl.implementation_singleton ({e})']
    missing = [f'Node.{a}' for a in NODE_ENTITY_LISTS if not hasattr(rnode, a)]
    try:  # six entity counts and the context, as _wait_plan builds them
        ws = _rclpy.WaitSet(0, 0, 0, 0, 0, 0, rnode.context.handle)
        missing += [f'WaitSet.{m}' for m in WAITSET_METHODS if not hasattr(ws, m)]
    except Exception as e:  # noqa: BLE001  (any failure: the wait set is not the one we know)
        missing.append(f'WaitSet(6 counts, context) ({type(e).__name__})')
    for name in ('_guard', '_sigint_gc'):
        gc = getattr(executor, name, None)
        if not (hasattr(gc, 'trigger') and hasattr(getattr(gc, 'handle', None), 'pointer')):
            missing.append(f'SingleThreadedExecutor.{name}')
    if not hasattr(getattr(Subscription, 'CallbackType', None), 'MessageOnly'):
        missing.append('Subscription.CallbackType.MessageOnly')
    return missing


def entities_missing(subscriptions: list[Any], waitables: list[Any]) -> list[str]:
    """What the exact-entity wait needs of each subscription and waitable that one lacks."""
    missing = {
        f'Subscription.{a}'
        for s in subscriptions
        for a in SUBSCRIPTION_ATTRIBUTES
        if not hasattr(s, a)
    }
    missing |= {
        'Subscription.handle.take_message'
        for s in subscriptions
        if not hasattr(getattr(s, 'handle', None), 'take_message')
    }
    missing |= {f'Waitable.{m}' for w in waitables for m in WAITABLE_METHODS if not hasattr(w, m)}
    return sorted(missing)


def to_rclpy_qos(qos: QoSProfile) -> Any:
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile as RQoS,
        ReliabilityPolicy,
    )

    return RQoS(
        history=HistoryPolicy.KEEP_ALL if qos.history == KEEP_ALL else HistoryPolicy.KEEP_LAST,
        depth=int(qos.depth) if qos.history != KEEP_ALL else 0,
        reliability=ReliabilityPolicy.RELIABLE
        if qos.reliability == RELIABLE
        else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL
        if qos.durability == TRANSIENT_LOCAL
        else DurabilityPolicy.VOLATILE,
    )


def from_rclpy_qos(q: Any) -> QoSProfile:
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy

    reliability = BEST_EFFORT if q.reliability == ReliabilityPolicy.BEST_EFFORT else RELIABLE
    durability = TRANSIENT_LOCAL if q.durability == DurabilityPolicy.TRANSIENT_LOCAL else VOLATILE
    if q.history == HistoryPolicy.KEEP_ALL:
        return QoSProfile(depth=0, reliability=reliability, durability=durability, history=KEEP_ALL)
    return QoSProfile(depth=max(1, int(q.depth)), reliability=reliability, durability=durability)


def _rcl_param_type(ptype: str) -> Any:
    from rclpy.parameter import Parameter

    return {
        P.BOOL: Parameter.Type.BOOL,
        P.INT: Parameter.Type.INTEGER,
        P.DOUBLE: Parameter.Type.DOUBLE,
        P.STRING: Parameter.Type.STRING,
        P.BOOL_ARRAY: Parameter.Type.BOOL_ARRAY,
        P.INT_ARRAY: Parameter.Type.INTEGER_ARRAY,
        P.DOUBLE_ARRAY: Parameter.Type.DOUBLE_ARRAY,
        P.STRING_ARRAY: Parameter.Type.STRING_ARRAY,
    }[ptype]


def _lifecycle_entity(node: 'RclpyNode') -> Any:
    """An rclpy ManagedEntity whose transitions run the node's `on_transition` callbacks."""
    from rclpy.lifecycle import ManagedEntity, TransitionCallbackReturn

    def run(transition: str) -> Any:
        # the state is tracked here from the transitions (public API only): during a callback the
        # transition state, after it the state a success or a failure leads to
        node._lc_state = _TRANSITION_STATES[transition]
        ok = node._run_transition(transition)
        node._lc_state = _AFTER[transition][0 if ok else 1]
        return TransitionCallbackReturn.SUCCESS if ok else TransitionCallbackReturn.FAILURE

    class Entity(ManagedEntity):
        def on_configure(self, state: Any) -> Any:
            return run('configure')

        def on_activate(self, state: Any) -> Any:
            return run('activate')

        def on_deactivate(self, state: Any) -> Any:
            return run('deactivate')

        def on_cleanup(self, state: Any) -> Any:
            return run('cleanup')

        def on_shutdown(self, state: Any) -> Any:
            return run('shutdown')

        def on_error(self, state: Any) -> Any:
            node._lc_state = 'unconfigured'
            return TransitionCallbackReturn.SUCCESS  # back to unconfigured

    return Entity()


# lifecycle_msgs' labels: the transition state of each transition, and where it leads
_TRANSITION_STATES = {
    'configure': 'configuring',
    'activate': 'activating',
    'deactivate': 'deactivating',
    'cleanup': 'cleaningup',
    'shutdown': 'shuttingdown',
}
_AFTER = {  # (on success, on failure)
    'configure': ('inactive', 'unconfigured'),
    'activate': ('active', 'inactive'),
    'deactivate': ('inactive', 'active'),
    'cleanup': ('unconfigured', 'inactive'),
    'shutdown': ('finalized', 'finalized'),
}


def _answer_every_lifecycle_request(node: 'RclpyNode') -> None:
    """Make rclpy's lifecycle services answer every request.

    rclpy's ChangeState handler raises when a transition named by id alone (label empty) is not
    valid from the current state; the executor then logs the error and the client never gets a
    response. Each lifecycle service's callback (public `Service.callback`) is wrapped so that
    such a request is answered with the response's defaults (`success: false` for ChangeState)
    and one warning line naming the transition and the state."""
    for srv in list(node._rnode.services):
        if srv.srv_name.rsplit('/', 1)[-1] not in _LIFECYCLE_SERVICES:
            continue
        srv.callback = _answering(node, srv.srv_name, srv.callback)


_LIFECYCLE_SERVICES = (
    'change_state',
    'get_state',
    'get_available_states',
    'get_available_transitions',
    'get_transition_graph',
)


def _answering(node: 'RclpyNode', name: str, callback: Callable[[Any, Any], Any]) -> Any:
    guard = CallbackGuard(node, f'service {name}')

    def on_request(request: Any, response: Any) -> Any:
        try:
            return callback(request, response)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as e:  # noqa: BLE001  (rclpy's own handler raised: answer anyway)
            transition = getattr(request, 'transition', None)
            what = (
                f'transition id {transition.id} (label {transition.label!r})'
                if transition is not None
                else 'request'
            )
            guard.errors += 1
            guard.report(
                f'{what} refused in state {node.lifecycle_state()!r}: '
                f'{type(e).__name__}: {str(e).splitlines()[0] if str(e) else "invalid"}',
                'warning',
                'refused',
            )
            if hasattr(response, 'success'):
                response.success = False
            return response

    return on_request


class RclpyPublisher(PublisherBase):
    def __init__(
        self, node: 'RclpyNode', cls: type, type_name: str, pub: Any, qos: QoSProfile
    ) -> None:
        self.node = node
        self.msg_class = cls
        self.type_name = type_name
        self.qos = qos
        self._pub = pub

    @property
    def topic_name(self) -> str:
        return self._pub.topic_name

    def publish(self, msg: Any) -> None:
        """A message of this publisher's (rclpy) class, or bytes (serialized CDR)."""
        if isinstance(msg, (bytearray, memoryview)):
            msg = bytes(msg)
        self._pub.publish(msg)

    def publish_raw(self, data: bytes | bytearray | memoryview) -> None:
        self._pub.publish(bytes(data))

    def get_subscription_count(self) -> int:
        return int(self._pub.get_subscription_count())

    def get_publisher_count(self) -> int | None:
        return int(self.node._rnode.count_publishers(self.topic_name))

    def wait_for_acks(self, timeout_s: float = 5.0) -> bool:
        from rclpy.duration import Duration

        return bool(self._pub.wait_for_all_acked(Duration(nanoseconds=int(timeout_s * 1e9))))

    def destroy(self) -> None:
        self.node._rnode.destroy_publisher(self._pub)


def _source_ns(info: Any) -> int:
    """The publisher's source timestamp from rclpy's message info dict (0 if it has none)."""
    try:
        return int(info.get('source_timestamp') or 0)
    except (AttributeError, TypeError, ValueError):
        return 0


class RclpySubscription(SubscriptionBase):
    def __init__(
        self, node: 'RclpyNode', type_name: str, qos: QoSProfile, raw: bool, guard: CallbackGuard
    ) -> None:
        self.node = node
        self.type_name = type_name
        self.qos = qos
        self.raw = raw
        self.guard = guard
        self.received = 0
        self.malformed = 0  # rmw drops those before us; see RclpyNode._b_spin_once
        self._sub: Any = None
        # what never reached us (overwritten in a keep-last queue, undecodable), from the
        # publication sequence numbers rmw_fastrtps puts in the message info
        # (the publisher count, a graph lookup of ~4 us, is asked only when a sample is missing)
        self.gaps = SequenceGaps(self.get_publisher_count)
        self._sequenced: bool | None = None  # None: no sample yet; False: rmw gives none

    @property
    def lost(self) -> int | None:  # type: ignore[override]
        return None if self._sequenced is False else self.gaps.lost

    def _sequence(self, info: Any) -> None:
        try:
            seq = info.get('publication_sequence_number')
        except AttributeError:
            seq = None
        if not seq:  # rmw: RMW_MESSAGE_INFO_SEQUENCE_NUMBER_UNSUPPORTED (None or 0)
            if self._sequenced is None:
                self._sequenced = False
            return
        self._sequenced = True
        self.gaps.see(int(seq))

    @property
    def topic_name(self) -> str:
        return self._sub.topic_name

    @property
    def callback_errors(self) -> int:
        return self.guard.errors

    def get_publisher_count(self) -> int:
        return int(self.node._rnode.count_publishers(self.topic_name))

    def offered_qos_profiles(self) -> list[QoSProfile]:
        infos = self.node._rnode.get_publishers_info_by_topic(self.topic_name)
        return [from_rclpy_qos(i.qos_profile) for i in infos]

    def destroy(self) -> None:
        self.node._rnode.destroy_subscription(self._sub)


class RclpyNode(Node):
    backend = 'rclpy'

    def __init__(
        self,
        default_name: str,
        argv: list[str] | None = None,
        namespace: str | None = None,
        handle_signals: bool = True,
        managed: bool = False,
    ) -> None:
        super().__init__(default_name, argv, namespace, handle_signals)
        ok, reason = probe()
        if not ok:
            raise RuntimeError(f'rclpy backend unavailable: {reason}')
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node as RNode

        self._managed = bool(managed)
        self._lc_state = 'unconfigured'  # a lifecycle node starts unconfigured
        if managed:
            from rclpy.lifecycle import LifecycleNode as RNode
        try:
            self._rnode = RNode(
                default_name,
                namespace=namespace or '',
                cli_args=self._args.rcl_args() or None,
                use_global_arguments=False,
                allow_undeclared_parameters=False,
                automatically_declare_parameters_from_overrides=False,
            )
        except Exception as e:  # noqa: BLE001  (rcl rejected an argument or a name)
            first = str(e).split(', at ')[0].strip().splitlines()[0] if str(e) else type(e).__name__
            raise ArgumentError(f'rcl: {first}') from None
        # rcl applied __node/__ns itself; they must agree with ours
        self._name = self._rnode.get_name()
        self._namespace = self._rnode.get_namespace()
        self._fqn = self._rnode.get_fully_qualified_name()
        self._internal_set = False
        self._rnode.add_on_set_parameters_callback(self._on_set_parameters)
        if managed:
            self._rnode.add_managed_entity(_lifecycle_entity(self))
            _answer_every_lifecycle_request(self)
        self._pump_ws: Any = None
        self._executor = SingleThreadedExecutor(context=self._rnode.context)
        self._executor.add_node(self._rnode)
        self._wake_gc = self._rnode.create_guard_condition(lambda: None)
        self._exec_guard = CallbackGuard(self, 'executor')
        self._ran = 0
        self._exact_wait = os.environ.get('LASER_RCLPY_EXECUTOR', 'exact') != 'stock'
        if self._exact_wait:
            self._use_stock_executor_if_missing(exact_wait_missing(self._rnode, self._executor))
        self._plan: tuple[Any, ...] | None = None  # _wait_plan's cache
        self._events_polled = 0.0
        level = self._initial_log_level()
        if level != 'info':
            try:
                from rclpy.logging import LoggingSeverity

                self._rnode.get_logger().set_level(
                    getattr(LoggingSeverity, level.upper().replace('WARNING', 'WARN'))
                )
            except Exception:  # noqa: BLE001
                pass

    def message_class(self, type_name: Any) -> type:
        return msg_class(type_name)

    def get_logger(self) -> Any:
        return self._rnode.get_logger()

    # ---- lifecycle

    @property
    def managed(self) -> bool:
        return self._managed

    def lifecycle_state(self) -> str:
        if not self._managed:
            return 'active'
        return self._lc_state

    def pump_subscriptions(self, timeout_s: float = 0.01) -> int:
        """Wait on the subscriptions alone and run the ready ones (not the executor: this is
        called from inside one of its callbacks, e.g. a SetParameters that loads a model)."""
        from rclpy.impl.implementation_singleton import (
            rclpy_implementation as _rclpy,
        )

        subs = list(self._rnode.subscriptions)
        if not subs:
            time.sleep(timeout_s)
            return 0
        if self._pump_ws is None or self._pump_ws[0] != tuple(map(id, subs)):
            self._pump_ws = (
                tuple(map(id, subs)),
                _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, self._rnode.context.handle),
            )
        ws = self._pump_ws[1]
        ws.clear_entities()
        for e in subs:
            ws.add_subscription(e.handle)
        ws.wait(int(timeout_s * 1e9))
        ready = ws.get_ready_entities('subscription')
        before = self._ran
        for sub in subs:
            if sub.handle.pointer in ready:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
                if taken is not None:
                    if sub._callback_type is sub.CallbackType.MessageOnly:
                        sub.callback(taken[0])
                    else:
                        sub.callback(*taken)
        return self._ran - before

    def resolve_topic_name(self, topic: str) -> str:
        try:
            return self._rnode.resolve_topic_name(topic)
        except Exception:  # noqa: BLE001
            return super().resolve_topic_name(topic)

    # ---- parameters: value decided by node.py, mirrored into rclpy

    def _descriptor(self, name: str) -> Any:
        """The rcl_interfaces ParameterDescriptor of a declared parameter (type, description,
        read_only, range; choices in additional_constraints)."""
        from rcl_interfaces.msg import (
            FloatingPointRange,
            IntegerRange,
            ParameterDescriptor,
        )

        d = self.describe_parameter(name)
        desc = ParameterDescriptor(
            name=name,
            type=_rcl_param_type(d.type).value,
            description=d.description,
            read_only=d.read_only,
        )
        if d.choices is not None:
            desc.additional_constraints = 'one of: ' + ', '.join(map(str, d.choices))
        if d.min is not None or d.max is not None:
            if d.type in (P.INT, P.INT_ARRAY):
                desc.integer_range = [
                    IntegerRange(
                        from_value=int(d.min) if d.min is not None else INT64_MIN,
                        to_value=int(d.max) if d.max is not None else INT64_MAX,
                        step=0,
                    )
                ]
            elif d.type in (P.DOUBLE, P.DOUBLE_ARRAY):
                desc.floating_point_range = [
                    FloatingPointRange(
                        from_value=float(d.min) if d.min is not None else -math.inf,
                        to_value=float(d.max) if d.max is not None else math.inf,
                        step=0.0,
                    )
                ]
        return desc

    def _b_declare_parameter(self, name: str, ptype: str, value: Any, description: str) -> None:

        rtype = _rcl_param_type(ptype)
        desc = self._descriptor(name)
        # declared with its value, or, for an empty array (whose type rclpy cannot infer) typed
        # but unset and then set (bypassing the read-only check: this is the declaration)
        typed_unset = value is None or (isinstance(value, list) and not value)
        self._internal_set = True
        try:
            self._rnode.declare_parameter(
                name, rtype if typed_unset else value, desc, ignore_override=True
            )
        finally:
            self._internal_set = False
        if typed_unset and value is not None:
            self._b_set_parameter(name, ptype, value)

    def _b_set_parameter(self, name: str, ptype: str, value: Any) -> None:
        from rclpy.parameter import Parameter

        param = Parameter(name, _rcl_param_type(ptype), value)
        self._internal_set = True
        try:
            # the node's own set: with the descriptor given, rclpy skips the read-only check
            r = self._rnode._set_parameters_atomically_common(
                [param], {name: self._descriptor(name)}
            )
        finally:
            self._internal_set = False
        if not r.successful:
            raise P.ParameterError(
                f"parameter '{name}' of node '{self._fqn}': rclpy refused {value!r}: {r.reason}",
                name,
            )

    def _on_set_parameters(self, params: list[Any]) -> Any:
        """rclpy's on-set callback: a SetParameters from outside goes through the shared checks
        and the node's change callbacks (read-only, type and range rclpy has checked already)."""
        from rcl_interfaces.msg import SetParametersResult

        if self._internal_set:
            return SetParametersResult(successful=True)
        for p in params:
            reason = self.apply_parameter_change(p.name, p.value)
            if reason is not None:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    # ---- entities

    def _b_create_publisher(
        self, msg_type: Any, topic: str, resolved: str, qos: QoSProfile
    ) -> RclpyPublisher:
        cls = msg_class(msg_type)
        type_name = normalize_type_name(cls)
        pub = self._rnode.create_publisher(cls, topic, to_rclpy_qos(qos))
        return RclpyPublisher(self, cls, type_name, pub, qos)

    def _b_create_subscription(
        self,
        msg_type: Any,
        topic: str,
        resolved: str,
        callback: Callable[..., Any],
        qos: QoSProfile,
        raw: bool,
    ) -> RclpySubscription:
        cls = msg_class(msg_type)
        type_name = normalize_type_name(cls)
        guard = CallbackGuard(self, f'subscription {resolved} [{type_name}]')
        wrapper = RclpySubscription(self, type_name, qos, raw, guard)

        # two parameters: rclpy passes the message info too (its sequence number: wrapper.lost)
        if raw:

            def on_msg(data: Any, info: Any) -> None:
                wrapper.received += 1
                self._ran += 1
                wrapper._sequence(info)
                guard.call(callback, bytes(data), MessageInfo(time.time_ns(), _source_ns(info)))
        else:

            def on_msg(msg: Any, info: Any) -> None:
                wrapper.received += 1
                self._ran += 1
                wrapper._sequence(info)
                guard.call(callback, msg)

        wrapper._sub = self._rnode.create_subscription(
            cls, topic, on_msg, to_rclpy_qos(qos), raw=raw
        )
        return wrapper

    def _b_create_timer(self, period_s: float, callback: Callable[[], Any]) -> Any:
        guard = CallbackGuard(self, f'timer ({period_s:g} s)')

        def on_timer() -> None:
            self._ran += 1
            guard.call(callback)

        timer = self._rnode.create_timer(period_s, on_timer)
        try:
            timer.period_s = period_s
        except AttributeError:
            pass
        return timer

    def _b_create_service(
        self, srv_type: str, name: str, callback: Callable[[Any, Any], Any]
    ) -> Any:
        pkg, sub, base = srv_type.strip('/').split('/')
        try:
            cls = getattr(importlib.import_module(f'{pkg}.{sub}'), base)
        except (ImportError, AttributeError):
            raise ImportError(
                f'{srv_type} not found: install ros-jazzy-{pkg.replace("_", "-")}'
            ) from None
        guard = CallbackGuard(self, f'service {name} [{srv_type}]')

        def on_request(request: Any, response: Any) -> Any:
            self._ran += 1
            out: list[Any] = [response]
            guard.call(lambda: out.__setitem__(0, callback(request, response)))
            return out[0]

        return self._rnode.create_service(cls, name, on_request)

    # ---- executor

    def _b_wake(self) -> None:
        try:
            self._wake_gc.trigger()
        except Exception:  # noqa: BLE001
            pass

    # Services, clients and QoS events (incompatible QoS or type...) are waited on at most this
    # often: each is one more condition in every rmw wait (a node has 7 services for parameters
    # and type descriptions, ~2 event handlers per publisher and subscription), measured ~6 us
    # each per wait; a `ros2 param` answer or a QoS warning 0.1 s later is still prompt.
    EVENT_POLL_S = 0.1

    def _use_stock_executor_if_missing(self, missing: list[str]) -> None:
        """Spin with the stock executor from now on when the exact wait's internals are missing."""
        if missing:
            self._exact_wait = False
            self._rnode.get_logger().warning(
                f'this rclpy lacks what the exact-entity wait uses ({", ".join(missing)}); '
                'spinning with the stock SingleThreadedExecutor'
            )

    def _wait_plan(self) -> tuple[Any, ...]:
        """The node's entities, and per entity set (their identities) the two wait sets:
        ``fast`` (subscriptions, timers, clients, services, guard conditions) and ``full``
        (``fast`` plus the QoS-event waitables); None where a waitable is of a kind we do not
        model (it then goes through the stock executor)."""
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        n, ex = self._rnode, self._executor
        subs, timers, clients, services = (
            list(n.subscriptions),
            list(n.timers),
            list(n.clients),
            list(n.services),
        )
        guards = [*n.guards, ex._guard, ex._sigint_gc]
        waitables = list(n.waitables)
        key = tuple(map(id, (*subs, *timers, *clients, *services, *guards, *waitables)))
        if self._plan is not None and self._plan[0] == key:
            return self._plan
        missing = entities_missing(subs, waitables)
        if missing:  # checked once per set of entities
            self._use_stock_executor_if_missing(missing)
            self._plan = (
                key,
                False,
                subs,
                timers,
                clients,
                services,
                guards,
                waitables,
                None,
                None,
            )
            return self._plan
        nums = [w.get_num_entities() for w in waitables]
        modeled = not any(
            k.num_subscriptions
            or k.num_timers
            or k.num_clients
            or k.num_services
            or k.num_guard_conditions
            for k in nums
        )
        fast = _rclpy.WaitSet(len(subs), len(guards), len(timers), 0, 0, 0, n.context.handle)
        full = _rclpy.WaitSet(
            len(subs),
            len(guards),
            len(timers),
            len(clients),
            len(services),
            sum(k.num_events for k in nums),
            n.context.handle,
        )
        self._plan = (key, modeled, subs, timers, clients, services, guards, waitables, fast, full)
        return self._plan

    def _wait_exact(self, timeout_s: float) -> None:
        """One wait on exactly this node's entities, then its ready subscriptions taken and
        run here.

        rclpy's ``SingleThreadedExecutor.spin_once`` rebuilds its wait set through a Python
        generator on every call (a context manager per entity, a timeout ``Timer``, a ``Task`` per
        callback), and waits on every QoS-event handler each time: measured here 212 us per
        ``spin_once(0)`` of an idle bridge-sized node (170 us of it in rmw's wait and the event
        handlers), the largest share of a closed-loop step's ROS overhead. Here the
        wait sets are built once per set of entities; subscriptions, timers, clients, services
        and guard conditions are waited on every time, the QoS events every ``EVENT_POLL_S``;
        ready subscriptions are taken and their callbacks called directly, and anything else that
        is ready (timers, parameter services, clients, events) is handed to the executor, which
        dispatches it exactly as before. ``LASER_RCLPY_EXECUTOR=stock`` uses the executor alone
        (benchmarks/bench_pipeline.py compares both).
        """
        (_, modeled, subs, timers, clients, services, guards, waitables, fast, full) = (
            self._wait_plan()
        )
        ex = self._executor
        if not modeled:  # a waitable we do not model, or internals missing: the stock path
            ex.spin_once(timeout_sec=timeout_s)
            return
        now = time.monotonic()
        slow = bool(waitables or services or clients)
        with_events = slow and now - self._events_polled >= self.EVENT_POLL_S
        if with_events:
            self._events_polled = now
        ws = full if with_events else fast
        ws.clear_entities()
        for e in subs:
            ws.add_subscription(e.handle)
        for e in timers:
            ws.add_timer(e.handle)
        for e in guards:
            ws.add_guard_condition(e.handle)
        if with_events:
            for e in clients:
                ws.add_client(e.handle)
            for e in services:
                ws.add_service(e.handle)
            for w in waitables:
                w.add_to_wait_set(ws)
            # block no longer than the next poll of the slow entities is due
            timeout_s = min(timeout_s, self.EVENT_POLL_S)
        elif slow:
            timeout_s = min(timeout_s, max(0.0, self._events_polled + self.EVENT_POLL_S - now))
        ws.wait(int(timeout_s * 1e9))
        self._run_ready_subscriptions(ws, subs)
        if self._executor_has_work(ws, guards, waitables, with_events):
            ex.spin_once(timeout_sec=0)

    @staticmethod
    def _run_ready_subscriptions(ws: Any, subs: list[Any]) -> None:
        """Take each subscription that ``ws`` reports ready and call its callback here."""
        ready = ws.get_ready_entities('subscription')
        if ready:
            for sub in subs:
                if sub.handle.pointer in ready:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
                    if taken is not None:
                        if sub._callback_type is sub.CallbackType.MessageOnly:
                            sub.callback(taken[0])
                        else:
                            sub.callback(*taken)

    def _executor_has_work(
        self, ws: Any, guards: list[Any], waitables: list[Any], with_events: bool
    ) -> bool:
        """Whether anything but a subscription is ready in ``ws`` (a guard condition other than
        our wake-up, a timer, or, on a wait that polled them, a client, service or QoS event):
        the executor then dispatches it."""
        ex = self._executor
        # guard conditions are consumed by the wait: ours only wakes us; the executor's own
        # (_guard: node added/removed) is retriggered so that its next spin sees it
        gready = ws.get_ready_entities('guard_condition')
        other_guard = False
        if gready:
            if ex._guard.handle.pointer in gready:
                ex._guard.trigger()
                other_guard = True
            other_guard = other_guard or any(
                g.handle.pointer in gready for g in guards[:-2] if g is not self._wake_gc
            )
        return bool(
            other_guard
            or ws.get_ready_entities('timer')
            or (
                with_events
                and (
                    ws.get_ready_entities('client')
                    or ws.get_ready_entities('service')
                    or any(w.is_ready(ws) for w in waitables)
                )
            )
        )

    def _b_spin_once(self, timeout_s: float) -> int:
        from rclpy.executors import ExternalShutdownException

        before = self._ran
        try:
            if self._exact_wait:
                self._wait_exact(min(timeout_s, 0.1))
            else:
                self._executor.spin_once(timeout_sec=min(timeout_s, 0.1))
        except ExternalShutdownException:
            self._stop.set()
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as e:  # noqa: BLE001  (e.g. a sample rmw failed to deserialise)
            if not self._rnode.context.ok():
                self._stop.set()
            else:
                self._exec_guard.report(f'{type(e).__name__}: {e}; continuing', 'warning')
        return self._ran - before

    def _b_destroy(self) -> None:
        try:
            self._executor.remove_node(self._rnode)
            self._executor.shutdown(timeout_sec=0.5)
        except Exception:  # noqa: BLE001
            pass
        try:
            self._rnode.destroy_node()
        except Exception:  # noqa: BLE001
            pass
