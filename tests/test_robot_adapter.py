"""laser_robot_adapter (laser_ros/robot_adapter.py): a robot's messages -> the policy's
observation by the recorded mapping, a chunk's points -> the robot's command messages, and
nothing unsafe sent on."""

from __future__ import annotations

import json
import math

import pytest

from laser_ros.comm import msg_type
from laser_ros.robot_adapter import (
    AdapterError,
    RobotAdapter,
    fill_field,
    load_recording,
    read_field,
)
from laser_train.data.from_topics import parse_field


def test_fields_are_read_in_the_order_from_bags_reads_them():
    """A nested message gives its numeric fields in declaration order with the header skipped,
    an array its values, a slice part of them: the same numbers `laser-data from-bags` took from
    the recorded messages (an observation assembled in another order is another input)."""
    PointStamped = msg_type('geometry_msgs/msg/PointStamped')
    JointState = msg_type('sensor_msgs/msg/JointState')
    p = PointStamped()
    p.header.stamp.sec = 99
    p.point.x, p.point.y, p.point.z = 0.1, -0.2, 0.3
    assert read_field(p, parse_field('/t:point')) == pytest.approx([0.1, -0.2, 0.3])
    assert read_field(p, parse_field('/t:')) == pytest.approx([0.1, -0.2, 0.3])  # no header
    assert read_field(p, parse_field('/t:point.y')) == pytest.approx([-0.2])
    js = JointState(position=[1.0, 2.0, 3.0], velocity=[4.0, 5.0, 6.0])
    assert read_field(js, parse_field('/j:velocity[1:]')) == [5.0, 6.0]
    assert read_field(js, parse_field('/j:position[0]')) == [1.0]
    with pytest.raises(AdapterError, match='no field'):
        read_field(js, parse_field('/j:positions'))


def test_a_point_fills_the_command_field_and_nothing_else():
    F64 = msg_type('std_msgs/msg/Float64MultiArray')
    m = fill_field(F64(), parse_field('/arm/command:data'), [0.25, -0.5])
    assert list(m.data) == [0.25, -0.5]
    Twist = msg_type('geometry_msgs/msg/Twist')
    t = fill_field(Twist(), parse_field('/cmd_vel:'), [1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    assert (t.linear.x, t.linear.z, t.angular.x, t.angular.z) == (1.0, 3.0, 4.0, 6.0)
    t = fill_field(Twist(), parse_field('/cmd_vel:linear'), [0.5, 0.0, 0.0])
    assert t.linear.x == 0.5 and t.angular.z == 0.0
    with pytest.raises(AdapterError, match='fewer'):
        fill_field(Twist(), parse_field('/cmd_vel:linear'), [0.5, 0.0, 0.0, 1.0])
    with pytest.raises(AdapterError, match='too few'):
        fill_field(Twist(), parse_field('/cmd_vel:'), [0.5])
    with pytest.raises(AdapterError, match='slice'):
        fill_field(F64(), parse_field('/arm/command:data[0]'), [0.5])


def _policy(tmp_path, recording, scale=None):
    meta = {'recording': recording} if recording is not None else {}
    if scale:
        meta['action_scale'] = scale
    doc = {'spec': {'obs_dim': 7, 'action_dim': 2, 'horizon': 5}, 'metadata': meta}
    (tmp_path / 'policy.json').write_text(json.dumps(doc))
    return str(tmp_path)


RECORDING = {
    'observations': ['/r/joint_states:position', '/r/target:point'],
    'action': '/r/command:data',
    'episode_topic': '',
    'episode_gap_s': 0.15,
    'types': {
        '/r/joint_states': 'sensor_msgs/msg/JointState',
        '/r/target': 'geometry_msgs/msg/PointStamped',
        '/r/command': 'std_msgs/msg/Float64MultiArray',
    },
}


def test_the_mapping_comes_from_the_policy_file_or_a_yaml(tmp_path):
    rec = load_recording(_policy(tmp_path, RECORDING, {'low': [-2, 0], 'high': [2, 5]}), '')
    assert rec['observations'] == RECORDING['observations'] and rec['action_dim'] == 2
    assert rec['action_range'] == ([-2, 0], [2, 5]) and rec['episode_gap_s'] == 0.15
    y = tmp_path / 'm.yaml'
    y.write_text('observations: /a:position\naction: /c:data\ntypes: {/a: x/msg/Y}\n')
    assert load_recording('', str(y))['observations'] == ['/a:position']
    with pytest.raises(AdapterError, match='one of'):
        load_recording('', '')
    (tmp_path / 'sim').mkdir()
    with pytest.raises(AdapterError, match='no recording mapping'):
        load_recording(_policy(tmp_path / 'sim', None), '')
    with pytest.raises(AdapterError, match='not a policy file'):
        load_recording(str(tmp_path / 'nowhere'), '')


class _FakeNode:
    """Just enough of laser_ros.comm.Node for the adapter's logic, with what it published."""

    def __init__(self):
        self.published: list[tuple[str, object]] = []

    def get_logger(self):
        class L:
            def warning(self, *a, **k):
                pass

        return L()

    def create_publisher(self, cls, topic, qos):
        node = self

        class P:
            def publish(self, m):
                node.published.append((topic, m))

        return P()

    def create_subscription(self, *a, **k):
        pass

    def create_timer(self, *a, **k):
        pass

    def now_msg(self):
        t = msg_type('builtin_interfaces/msg/Time')()
        t.sec, t.nanosec = 5, len(self.published)
        return t


def _adapter(tmp_path, scale=None):
    rec = load_recording(_policy(tmp_path, RECORDING, scale), '')
    from laser_ros.robot_adapter import PARAMETERS

    params = {k: v[0] for k, v in PARAMETERS.items()}
    node = _FakeNode()
    return RobotAdapter(node, params, rec), node


def _state(a, q):
    JointState, Point = (
        msg_type('sensor_msgs/msg/JointState'),
        msg_type('geometry_msgs/msg/PointStamped'),
    )
    t = Point()
    t.point.x, t.point.y = 0.1, 0.2
    a._on_sample('/r/target')(t)
    a._on_sample('/r/joint_states')(JointState(position=list(q)))


def _chunk(stamp_msg, points):
    JT, Pt = (
        msg_type('trajectory_msgs/msg/JointTrajectory'),
        msg_type('trajectory_msgs/msg/JointTrajectoryPoint'),
    )
    c = JT(points=[Pt(positions=p) for p in points])
    c.header.stamp = stamp_msg
    return c


def test_one_question_per_chunk_then_its_points_one_per_state(tmp_path):
    """The first state asks (the observation is the fields in mapping order); the answer's
    first point is the command; the next four states use the chunk's other points without
    asking; the sixth asks again."""
    a, node = _adapter(tmp_path)
    _state(a, [0.5, -0.5])
    ((topic, obs),) = node.published
    assert topic == '/laser/observation'
    assert list(obs.position) == pytest.approx([0.5, -0.5, 0.1, 0.2, 0.0])
    pts = [[0.1 * j, -0.1 * j] for j in range(5)]
    a.on_chunk(_chunk(obs.header.stamp, pts))
    for _ in range(4):
        _state(a, [0.0, 0.0])
    cmds = [m for t, m in node.published if t == '/r/command']
    assert [list(m.data) for m in cmds] == pts
    _state(a, [0.0, 0.0])
    assert node.published[-1][0] == '/laser/observation' and a.counts['chunks'] == 1


def test_no_unsafe_or_stale_point_is_ever_sent(tmp_path):
    """A chunk with a NaN, a point of the wrong size or one outside the policy's action range is
    dropped whole (counted) and the observation asked again; an answer to an older question is
    ignored."""
    a, node = _adapter(tmp_path, {'low': [-2.0, 0.0], 'high': [2.0, 5.0]})
    _state(a, [0.5, -0.5])
    stamp = node.published[-1][1].header.stamp
    old = msg_type('builtin_interfaces/msg/Time')(sec=1, nanosec=0)
    a.on_chunk(_chunk(old, [[0.0, 1.0]] * 5))
    assert a.counts['late_answers'] == 1
    for bad in ([[math.nan, 1.0]] * 5, [[0.0]] * 5, [[0.0, 6.0]] * 5, [[-2.5, 1.0]] * 5):
        a.on_chunk(_chunk(stamp, bad))
        stamp = node.published[-1][1].header.stamp  # asked again, a new stamp
        assert node.published[-1][0] == '/laser/observation'
    assert a.counts['rejected_chunks'] == 4
    assert not [m for t, m in node.published if t == '/r/command']
    a.on_chunk(_chunk(stamp, [[1.5, 4.5]] * 5))
    assert [list(m.data) for t, m in node.published if t == '/r/command'] == [[1.5, 4.5]]


def test_a_pause_between_steps_starts_the_next_episode_with_a_fresh_chunk(tmp_path):
    import time

    a, node = _adapter(tmp_path)
    _state(a, [0.5, -0.5])
    a.on_chunk(_chunk(node.published[-1][1].header.stamp, [[0.0, 0.0]] * 5))
    time.sleep(0.2)  # > episode_gap_s (0.15)
    _state(a, [0.0, 0.0])
    assert node.published[-1][0] == '/laser/observation' and a.counts['episodes'] == 1
    assert node.published[-1][1].header.frame_id == '1:0'


def test_a_state_before_its_other_fields_is_answered_when_they_arrive(tmp_path):
    """The robot's state and its target travel on their own topics: the first state can come
    before any target. A lockstep driver then waits for its command, so the adapter must ask as
    soon as the target arrives, not drop the step (which stalled the first run for good)."""
    a, node = _adapter(tmp_path)
    JointState = msg_type('sensor_msgs/msg/JointState')
    Point = msg_type('geometry_msgs/msg/PointStamped')
    a._on_sample('/r/joint_states')(JointState(position=[0.5, -0.5]))
    assert node.published == [] and a.counts['waited_for_field'] == 1
    t = Point()
    t.point.x = 0.1
    a._on_sample('/r/target')(t)
    ((topic, obs),) = node.published
    assert topic == '/laser/observation' and list(obs.position)[:3] == [0.5, -0.5, 0.1]


def test_a_slow_answer_is_not_taken_for_an_episode_end(tmp_path):
    """The pause that ends an episode is one of the robot's commands. An answer that takes
    longer than episode_gap_s (a policy node that started late, a loaded machine) delays the
    first command, not the next state after it: the chunk's remaining points must still be used
    (once, dropping them made every ROS rollout re-plan after its first step and differ from
    the in-process one)."""
    import time

    a, node = _adapter(tmp_path)
    _state(a, [0.5, -0.5])
    time.sleep(0.2)  # > episode_gap_s (0.15): the answer is late
    pts = [[0.1 * j, 0.0] for j in range(5)]
    a.on_chunk(_chunk(node.published[-1][1].header.stamp, pts))
    _state(a, [0.0, 0.0])  # the next state comes right after the first command
    cmds = [list(m.data) for t, m in node.published if t == '/r/command']
    assert cmds == pts[:2] and a.counts['episodes'] == 0


def _stamped(msg, ns):
    msg.header.stamp = msg_type('builtin_interfaces/msg/Time')(sec=ns // 10**9, nanosec=ns % 10**9)
    return msg


def test_a_question_waits_for_the_target_sent_with_the_state(tmp_path):
    """A new episode's target is published just before its first state but can arrive just
    after it: the question must use the new target (stamped like the state), not the last
    episode's. Once the old one made every ROS rollout start each episode towards the previous
    target."""
    a, node = _adapter(tmp_path)
    JointState = msg_type('sensor_msgs/msg/JointState')
    Point = msg_type('geometry_msgs/msg/PointStamped')
    old = Point()
    old.point.x = 0.9
    a._on_sample('/r/target')(_stamped(old, 1_000))
    a._on_sample('/r/joint_states')(_stamped(JointState(position=[0.5, -0.5]), 2_000))
    assert node.published == [] and a.counts['waited_for_sync'] == 1
    new = Point()
    new.point.x = -0.1
    a._on_sample('/r/target')(_stamped(new, 2_000))
    ((topic, obs),) = node.published
    assert list(obs.position)[2] == pytest.approx(-0.1)


def test_a_lagging_field_is_used_after_the_sync_timeout_and_counted(tmp_path):
    import time

    a, node = _adapter(tmp_path)
    JointState = msg_type('sensor_msgs/msg/JointState')
    Point = msg_type('geometry_msgs/msg/PointStamped')
    a._on_sample('/r/target')(_stamped(Point(), 1_000))  # published once, long ago
    a._on_sample('/r/joint_states')(_stamped(JointState(position=[0.5, -0.5]), 9_000))
    assert node.published == []
    time.sleep(a.p['sync_timeout_s'] + 0.05)
    a.check_timeout()
    assert node.published[-1][0] == '/laser/observation'
    assert a.counts['asked_with_older_fields'] == 1
