"""laser_robot_adapter: a robot's own topics <-> the policy node, by the mapping its data came from.

    laser_robot_adapter --ros-args -p policy:=laser_ros/policies/reacher-teleop

A policy trained on a robot's recordings (``laser-data from-bags`` with a mapping, then
``laser-train train`` with no ``--env``) observes what the mapping assembled: fields of the
robot's messages, concatenated in order, and acts on one field of its command topic. This node
does the same assembly live, so the robot's driver and the policy node need not know of each
other:

* it subscribes every observation topic of the mapping (recorded in ``policy.json``'s
  ``recording``, or the ``mapping`` YAML of ``laser-data from-bags``) and keeps each field's
  latest sample;
* a **step** is a message on the first observation topic (the robot's state; ``rate_hz`` > 0: a
  timer instead): with points of the current chunk left, the next one goes out as a command at
  once; else the assembled observation goes to the policy node (``observation_topic``,
  ``sensor_msgs/JointState``, ``position`` = the vector) and the chunk that answers it (its
  ``header.stamp``) gives the command;
* a command is the mapping's action message (``std_msgs/Float64MultiArray`` ``data``, a
  ``Twist``, any message whose field holds the action's numbers) filled with one point, already
  in the robot's units (the policy node maps chunks back); a point that is not finite, of
  another size, or outside the policy's action range (``action_scale`` where it has one, else
  [-1, 1]) is never sent: the chunk is dropped and counted, and a new one asked for;
* a new episode (a message on the mapping's ``episode_topic``, or a pause of the commands longer
  than its ``episode_gap_s``, as ``--episode-gap`` split the recordings) drops what is left of
  the chunk, as the recorded episodes began with a fresh one;
* an observation unanswered for ``answer_timeout_s`` (a policy node that started late, a lost
  message) is sent again with a new stamp (counted); a late answer to the old one is ignored.

The robot's state and its other topics travel on their own paths: a target published just
before the state can arrive just after it. So a question waits until every field has a sample,
and (``sync_stamps``, message_filters' rule) until every field whose message has a
``header.stamp`` has one stamped at least as late as the state's, for up to ``sync_timeout_s``
(then it asks with the latest, counted and warned); unstamped fields give their latest sample.
A lockstep driver sends nothing more until it gets its command, so waiting is safe; with
``rate_hz`` a step that has no sample yet of some field is skipped.
The counters are published on ``/diagnostics`` (status ``laser_robot_adapter``) every second
and printed as ``COUNTS {json}`` when the node stops. No torch: the policy folder is read as
JSON, the numbers go through the policy node.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from laser_ros import topics
from laser_ros.comm import QOS_DEFAULT, create_node, msg_type
from laser_ros.parameters import declare_parameters, handle_command_line
from laser_ros.policy_messages import stamp_ns
from laser_ros.topics import BRIDGE_CHUNK_QOS, TOPICS

NODE_NAME = 'laser_robot_adapter'
PROG = 'laser_robot_adapter'
RO = {'read_only': True}
PARAMETERS: dict[str, tuple[Any, ...]] = {
    'policy': ('', str, 'policy folder whose policy.json records the mapping (recording)', RO),
    'mapping': (
        '',
        str,
        'a from-bags mapping YAML instead (observations, action, episode_topic, episode_gap_s, '
        'plus types: {topic: message type} for topics this node cannot guess)',
        RO,
    ),
    'observation_topic': (topics.OBSERVATION, str, "the policy node's input", RO),
    'action_topic': (topics.ACTION_CHUNK, str, "the policy node's chunks", RO),
    'rate_hz': (
        0.0,
        float,
        'steps on a timer at this rate (0: one step per message on the first observation topic)',
        {'read_only': True, 'min': 0.0, 'max': 10_000.0},
    ),
    'sync_stamps': (
        True,
        bool,
        "a question waits until every stamped field has a sample stamped at least as late as "
        "the state's (message_filters' rule: a target sent beside the state can arrive after it)",
        RO,
    ),
    'sync_timeout_s': (
        0.1,
        float,
        'how long a question waits for a lagging stamped field before it uses the latest one '
        '(counted, warned)',
        {'read_only': True, 'min': 0.0, 'max': 3600.0},
    ),
    'answer_timeout_s': (
        0.5,
        float,
        'an observation unanswered this long is sent again',
        {'read_only': True, 'min': 0.01, 'max': 3600.0},
    ),
}


class AdapterError(ValueError):
    """A mapping or policy folder the adapter cannot serve; the message is one line."""


# ------------------------------------------------------------------ the mapping
def load_recording(policy: str, mapping: str) -> dict[str, Any]:
    """``{'observations': [...], 'action': ..., 'episode_topic', 'episode_gap_s', 'types',
    'action_range': (low, high) | None, 'obs_dim', 'action_dim', 'horizon'}``."""
    if bool(policy) == bool(mapping):
        raise AdapterError('give one of policy:=FOLDER or mapping:=FILE')
    spec: dict[str, Any] = {}
    meta: dict[str, Any] = {}
    if policy:
        path = Path(policy) / 'policy.json' if Path(policy).is_dir() else Path(policy)
        try:
            doc = json.loads(path.read_text())
            spec, meta = dict(doc['spec']), dict(doc['metadata'])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise AdapterError(f'{path}: not a policy file ({type(e).__name__}: {e})') from None
        rec = meta.get('recording')
        if not isinstance(rec, dict):
            raise AdapterError(
                f'{path}: no recording mapping (a policy trained on `laser-data from-bags` '
                'recordings has one); pass mapping:=FILE'
            )
    else:
        import yaml

        try:
            rec = yaml.safe_load(Path(mapping).read_text()) or {}
        except (OSError, yaml.YAMLError) as e:
            raise AdapterError(f'{mapping}: cannot read ({str(e).splitlines()[0]})') from None
    obs = rec.get('observations') or []
    obs = [obs] if isinstance(obs, str) else [str(o) for o in obs]
    if not obs or not rec.get('action'):
        raise AdapterError('the mapping needs observations: [TOPIC:FIELD, ...] and action')
    scale = meta.get('action_scale')
    return {
        'observations': obs,
        'action': str(rec['action']),
        'episode_topic': str(rec.get('episode_topic') or ''),
        'episode_gap_s': float(rec.get('episode_gap_s') or 0.0),
        'types': dict(rec.get('types') or {}),
        'action_range': (list(scale['low']), list(scale['high'])) if scale else None,
        'obs_dim': int(spec.get('obs_dim', 0)),
        'action_dim': int(spec.get('action_dim', 0)),
    }


# ------------------------------------------------------------------ fields of live messages
def _field_names(msg: Any) -> list[str]:
    if hasattr(msg, 'get_fields_and_field_types'):  # rclpy
        return list(msg.get_fields_and_field_types())
    return list(getattr(msg, '_fields', ()))  # laser_ros.msgs (the DDS backend)


def _is_message(v: Any) -> bool:
    return hasattr(v, 'get_fields_and_field_types') or hasattr(v, '_fields')


def numbers(value: Any, where: str) -> list[float]:
    """A live message field's numbers: an array its values, a number one, a nested message its
    numeric fields in declaration order (a header skipped), as ``laser-data from-bags`` reads
    the recorded ones."""
    if isinstance(value, (bool, int, float)):
        return [float(value)]
    if _is_message(value):
        out: list[float] = []
        for name in _field_names(value):
            if name != 'header':
                out += numbers(getattr(value, name), f'{where}.{name}')
        return out
    if isinstance(value, (str, bytes)):
        raise AdapterError(f'{where} is text, not numbers')
    try:
        items = list(value)
    except TypeError:
        items = None
    if items is None:
        try:
            return [float(value)]  # numpy scalars
        except (TypeError, ValueError):
            raise AdapterError(f'{where} is {type(value).__name__}, not numbers') from None
    return [x for v in items for x in numbers(v, where)]


def header_stamp(msg: Any) -> int | None:
    """``msg.header.stamp`` in ns (None: the message has no header, or a zero stamp)."""
    st = getattr(getattr(msg, 'header', None), 'stamp', None)
    if st is None:
        return None
    return stamp_ns(st) or None


def read_field(msg: Any, spec: Any) -> list[float]:
    """The numbers of ``spec`` (a from-bags FieldSpec) in ``msg``."""
    value = msg
    for name in spec.path:
        if not hasattr(value, name):
            raise AdapterError(f'{spec.text}: the message has no field {name!r}')
        value = getattr(value, name)
    nums = numbers(value, spec.text)
    if spec.index is not None:
        nums = nums[spec.index] if isinstance(spec.index, slice) else [nums[spec.index]]
    return nums


def fill_field(msg: Any, spec: Any, values: list[float]) -> Any:
    """``msg`` with ``spec``'s field set to ``values`` (an array field: the list; a nested
    message: its numeric fields in order); AdapterError when the sizes differ."""
    if spec.index is not None:
        raise AdapterError(f'{spec.text}: an action field cannot be a slice of one')
    parent, name = msg, None
    for name in spec.path[:-1]:
        parent = getattr(parent, name)
    last = spec.path[-1] if spec.path else None
    target = getattr(parent, last) if last else parent
    if _is_message(target):
        rest = list(values)
        _fill_message(target, rest, spec.text)
        if rest:
            raise AdapterError(f'{spec.text}: {len(values)} action values, the message has fewer')
        return msg
    if isinstance(target, (bool, int, float)):
        if len(values) != 1:
            raise AdapterError(f'{spec.text}: one number, {len(values)} action values')
        setattr(parent, last, float(values[0]))
        return msg
    setattr(parent, last, [float(v) for v in values])
    return msg


def _fill_message(target: Any, rest: list[float], where: str) -> None:
    for name in _field_names(target):
        if name == 'header':
            continue
        v = getattr(target, name)
        if _is_message(v):
            _fill_message(v, rest, where)
        elif isinstance(v, float):
            if not rest:
                raise AdapterError(f'{where}: too few action values for the message')
            setattr(target, name, float(rest.pop(0)))


# ------------------------------------------------------------------ the node
class RobotAdapter:
    """The node's state (module doc): latest samples, the current chunk, the counters."""

    def __init__(self, node: Any, params: dict[str, Any], rec: dict[str, Any]) -> None:
        from laser_train.data.from_topics import TopicsError, parse_field

        self.node, self.p, self.rec, self.log = node, params, rec, node.get_logger()
        try:
            self.fields = [parse_field(t) for t in rec['observations']]
            self.action = parse_field(rec['action'])
        except TopicsError as e:
            raise AdapterError(str(e)) from None
        self.latest: list[list[float] | None] = [None] * len(self.fields)
        self.stamps: list[int | None] = [None] * len(self.fields)  # each sample's header stamp
        self.trigger_stamp: int | None = None  # the state's (the first observation topic's)
        self.waiting_since = 0.0
        self.points: list[list[float]] = []
        self.pending: int | None = None  # stamp (ns) of the observation awaiting its chunk
        self.pending_obs: list[float] = []
        self.asked_at = 0.0
        self.last_command = -math.inf  # monotonic time of the last command sent
        self.waiting_for_fields = False
        self.episode = 0
        self.step_in_episode = 0
        self.counts = dict.fromkeys(
            (
                'steps',
                'commands',
                'observations_sent',
                'chunks',
                'resent',
                'late_answers',
                'rejected_chunks',
                'waited_for_field',
                'waited_for_sync',
                'asked_with_older_fields',
                'episodes',
            ),
            0,
        )
        self.JointState = msg_type('sensor_msgs/msg/JointState')
        self.Command = msg_type(self._type_of(self.action.topic))
        self.obs_pub = node.create_publisher(
            self.JointState, params['observation_topic'], TOPICS[topics.OBSERVATION].qos
        )
        self.cmd_pub = node.create_publisher(self.Command, self.action.topic, QOS_DEFAULT)
        node.create_subscription(
            'trajectory_msgs/msg/JointTrajectory',
            params['action_topic'],
            self.on_chunk,
            BRIDGE_CHUNK_QOS,
        )
        for topic in dict.fromkeys(f.topic for f in self.fields):
            node.create_subscription(
                self._type_of(topic), topic, self._on_sample(topic), QOS_DEFAULT
            )
        if rec['episode_topic']:
            ep_type = self._type_of(rec['episode_topic'])
            node.create_subscription(ep_type, rec['episode_topic'], self.on_episode, QOS_DEFAULT)
        if params['rate_hz'] > 0:
            node.create_timer(1.0 / params['rate_hz'], self.step)
        node.create_timer(min(0.1, params['answer_timeout_s'] / 2), self.check_timeout)
        self.Diag = msg_type('diagnostic_msgs/msg/DiagnosticArray')
        self.diag_pub = node.create_publisher(
            self.Diag, topics.DIAGNOSTICS, TOPICS[topics.DIAGNOSTICS].qos
        )
        node.create_timer(1.0, self.publish_diagnostics)

    def _type_of(self, topic: str) -> str:
        t = self.rec['types'].get(topic)
        if not t:
            raise AdapterError(f'{topic}: no message type in the mapping (types: {{topic: type}})')
        return str(t)

    # -- inputs ------------------------------------------------------------------------------
    def _on_sample(self, topic: str) -> Any:
        trigger = self.p['rate_hz'] <= 0 and topic == self.fields[0].topic

        def on_sample(msg: Any) -> None:
            stamp = header_stamp(msg)
            for i, f in enumerate(self.fields):
                if f.topic == topic:
                    self.latest[i], self.stamps[i] = read_field(msg, f), stamp
            if trigger:
                self.trigger_stamp = stamp
                self.step()
            elif self.waiting_for_fields:
                self.act()  # the step that came before its fields: ask if they are all here

        return on_sample

    def on_episode(self, _msg: Any) -> None:
        self.new_episode()

    def new_episode(self) -> None:
        self.points, self.pending = [], None
        self.episode += 1
        self.step_in_episode = 0
        self.counts['episodes'] += 1

    # -- a step: a command from the chunk, or a question to the policy -------------------------
    def step(self) -> None:
        now = time.monotonic()
        gap = self.rec['episode_gap_s']
        # a pause of the robot's commands is an episode's end (as --episode-gap split the
        # recordings): measured from the last command, so that a slow answer to this episode's
        # question is not taken for one
        if gap > 0 and self.last_command > -math.inf and now - self.last_command > gap:
            self.new_episode()
        self.counts['steps'] += 1
        self.act()

    def act(self, force: bool = False) -> None:
        if self.points:
            self.send(self.points.pop(0))
            return
        if self.pending is not None:
            return  # still waiting for the answer (rate mode: this tick holds)
        missing = [f.text for f, v in zip(self.fields, self.latest) if v is None]
        if missing:
            # answered when the last field arrives (a lockstep robot waits for this command);
            # a timer-driven one moves on with the next tick
            if not self.waiting_for_fields:
                self.counts['waited_for_field'] += 1
                self.log.warning(
                    f'no sample yet of {", ".join(missing)}', throttle_duration_sec=2.0
                )
            self.waiting_for_fields = self.p['rate_hz'] <= 0
            return
        behind = self.lagging_fields()
        if behind and not force:
            if not self.waiting_for_fields:
                self.waiting_for_fields, self.waiting_since = True, time.monotonic()
                self.counts['waited_for_sync'] += 1
            return
        if behind:
            self.counts['asked_with_older_fields'] += 1
            self.log.warning(
                f'{", ".join(behind)}: no sample stamped as late as the state after '
                f'{self.p["sync_timeout_s"]:g} s; asked with the latest (sync_stamps:=false if '
                'it is published less often than the state)',
                throttle_duration_sec=5.0,
            )
        self.waiting_for_fields = False
        self.ask([x for v in self.latest for x in v])

    def lagging_fields(self) -> list[str]:
        """Stamped fields whose sample is older than the state's stamp (sync_stamps)."""
        t = self.trigger_stamp
        if not self.p['sync_stamps'] or t is None:
            return []
        return [f.text for f, st in zip(self.fields, self.stamps) if st is not None and st < t]

    def ask(self, obs: list[float]) -> None:
        msg = self.JointState(position=[float(x) for x in obs])
        msg.header.stamp = self.node.now_msg()
        msg.header.frame_id = f'{self.episode}:{self.step_in_episode}'
        self.pending = stamp_ns(msg.header.stamp)
        self.pending_obs, self.asked_at = list(obs), time.monotonic()
        self.obs_pub.publish(msg)
        self.counts['observations_sent'] += 1

    def check_timeout(self) -> None:
        waited = time.monotonic() - self.waiting_since
        if self.waiting_for_fields and self.lagging_fields() and waited > self.p['sync_timeout_s']:
            self.act(force=True)
        if (
            self.pending is not None
            and time.monotonic() - self.asked_at > self.p['answer_timeout_s']
        ):
            self.counts['resent'] += 1
            self.ask(self.pending_obs)

    def on_chunk(self, msg: Any) -> None:
        stamp = stamp_ns(msg.header.stamp)
        if stamp != self.pending:
            self.counts['late_answers'] += 1
            return
        self.pending = None
        points = [list(p.positions) for p in msg.points]
        problem = self.chunk_problem(points)
        if problem:
            self.counts['rejected_chunks'] += 1
            self.log.warning(f'dropped a chunk: {problem}; asking again', throttle_duration_sec=1.0)
            self.ask(self.pending_obs)
            return
        self.counts['chunks'] += 1
        self.points = points
        self.send(self.points.pop(0))

    def chunk_problem(self, points: list[list[float]]) -> str | None:
        n = self.rec['action_dim']
        low, high = self.rec['action_range'] or ([-1.0] * n, [1.0] * n)
        if not points:
            return 'no points'
        for j, p in enumerate(points):
            if n and len(p) != n:
                return f'point {j} has {len(p)} values, the policy acts with {n}'
            if not all(math.isfinite(x) for x in p):
                return f'point {j} is not finite'
            if any(x < lo - 1e-6 or x > hi + 1e-6 for x, lo, hi in zip(p, low, high)):
                return f'point {j} is outside the action range'
        return None

    def send(self, point: list[float]) -> None:
        self.cmd_pub.publish(fill_field(self.Command(), self.action, point))
        self.last_command = time.monotonic()
        self.counts['commands'] += 1
        self.step_in_episode += 1

    # -- reporting ---------------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        Status = msg_type('diagnostic_msgs/msg/DiagnosticStatus')
        KeyValue = msg_type('diagnostic_msgs/msg/KeyValue')
        values = [KeyValue(key=k, value=str(v)) for k, v in self.counts.items()]
        values.append(KeyValue(key='action_topic', value=self.action.topic))
        bad = self.counts['rejected_chunks'] > 0
        st = Status(
            level=b'\x01' if bad else b'\x00',
            name=NODE_NAME,
            message='chunks dropped' if bad else 'ok',
            hardware_id='',
            values=values,
        )
        out = self.Diag(status=[st])
        out.header.stamp = self.node.now_msg()
        self.diag_pub.publish(out)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    handle_command_line(argv, PROG, PARAMETERS, __doc__)
    node = create_node(NODE_NAME, argv=argv)
    adapter = None
    try:
        params = declare_parameters(node, PARAMETERS)
        try:
            adapter = RobotAdapter(
                node, params, load_recording(params['policy'], params['mapping'])
            )
        except AdapterError as e:
            print(f'error: {e}', file=sys.stderr)
            return 2
        print('READY', flush=True)
        node.spin()
    finally:
        if adapter is not None:
            print('COUNTS ' + json.dumps(adapter.counts), flush=True)
        node.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
