"""`laser-data from-bags` on bags of standard ROS 2 messages that no part of the project wrote:
each mapping flag and each refusal, on small bags written here with rosbags' writer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from laser_train.data.cli import main as data_main
from laser_train.data.from_topics import Mapping, TopicsError, convert_topics, parse_field

pytestmark = pytest.mark.train

MS = 1_000_000


def write_bag(path: Path, episodes: list[dict], *, gap_s: float = 5.0, extra=None) -> Path:
    """A rosbag2 (MCAP) of a 3-joint arm: JointState at 100 Hz on /arm/joint_states, a
    Float64MultiArray command at 20 Hz on /arm/command, a Twist on /arm/base, a String on
    /arm/episode at each episode's start and a Bool on /arm/success at its end. Each episode:
    ``{'steps': n, 'success': bool}``; episodes are ``gap_s`` apart."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Header, Time = T['std_msgs/msg/Header'], T['builtin_interfaces/msg/Time']
    JointState, F64 = T['sensor_msgs/msg/JointState'], T['std_msgs/msg/Float64MultiArray']
    Layout = T['std_msgs/msg/MultiArrayLayout']
    Bool, String = T['std_msgs/msg/Bool'], T['std_msgs/msg/String']
    Twist, Vector3 = T['geometry_msgs/msg/Twist'], T['geometry_msgs/msg/Vector3']
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_js = w.add_connection('/arm/joint_states', JointState.__msgtype__, typestore=ts)
        c_cmd = w.add_connection('/arm/command', F64.__msgtype__, typestore=ts)
        c_ep = w.add_connection('/arm/episode', String.__msgtype__, typestore=ts)
        c_ok = w.add_connection('/arm/success', Bool.__msgtype__, typestore=ts)
        c_tw = w.add_connection('/arm/base', Twist.__msgtype__, typestore=ts)
        t0 = 10**18
        for e, ep in enumerate(episodes):
            w.write(c_ep, t0, ts.serialize_cdr(String(data=f'episode {e}'), String.__msgtype__))
            for k in range(ep['steps'] * 5 + 1):  # joint states at 100 Hz, first before the command
                t = t0 + 1 * MS + k * 10 * MS
                q = np.array([e, k, 0.5], float)
                msg = JointState(
                    header=Header(stamp=Time(sec=0, nanosec=0), frame_id=''),
                    name=['a', 'b', 'c'],
                    position=q,
                    velocity=-q,
                    effort=np.zeros(3),
                )
                w.write(c_js, t, ts.serialize_cdr(msg, JointState.__msgtype__))
                if k % 5 == 0 and k // 5 < ep['steps']:
                    tw = Twist(
                        linear=Vector3(x=1.0, y=2.0, z=float(k)),
                        angular=Vector3(x=0.0, y=0.0, z=0.0),
                    )
                    w.write(c_tw, t + MS, ts.serialize_cdr(tw, Twist.__msgtype__))
                    a = F64(layout=Layout(dim=[], data_offset=0), data=np.array([0.1 * k, -0.2]))
                    w.write(c_cmd, t + 2 * MS, ts.serialize_cdr(a, F64.__msgtype__))
            t_end = t0 + ep['steps'] * 50 * MS + 5 * MS
            w.write(c_ok, t_end, ts.serialize_cdr(Bool(data=ep['success']), Bool.__msgtype__))
            if extra:
                extra(w, ts, t_end)
            t0 += int(gap_s * 1e9)
    return path


EPS = [
    {'steps': 12, 'success': True},
    {'steps': 9, 'success': False},
    {'steps': 7, 'success': True},
]


@pytest.fixture(scope='module')
def bag(tmp_path_factory) -> Path:
    return write_bag(tmp_path_factory.mktemp('topics') / 'arm', EPS)


def _mapping(**kw) -> Mapping:
    base = dict(
        observations=[parse_field('/arm/joint_states:position')],
        action=parse_field('/arm/command:data'),
        episode_topic='/arm/episode',
        success_topic='/arm/success',
    )
    return Mapping(**{**base, **kw})


def _load(path: Path) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def test_episodes_steps_rewards_and_sidecar(bag, tmp_path):
    out = tmp_path / 'd.npz'
    s = convert_topics([str(bag)], _mapping(), str(out), log=lambda *_: None)
    d = _load(out)
    n = sum(e['steps'] for e in EPS)
    assert d['observations'].shape == (n, 3) and d['actions'].shape == (n, 2)
    # one step per command; its observation: the latest joint state at or before it
    assert np.allclose(d['observations'][:3], [[0, 0, 0.5], [0, 5, 0.5], [0, 10, 0.5]])
    assert np.allclose(d['actions'][:3], [[0.0, -0.2], [0.5, -0.2], [1.0, -0.2]])
    ends = np.flatnonzero(d['terminals'])
    assert list(ends) == [11, 20, 27]
    # sparse rewards: -1 everywhere but a successful episode's last transition (0, mask 0)
    assert list(np.flatnonzero(d['masks'] == 0)) == [10, 26]
    assert list(np.flatnonzero(d['rewards'] == 0)) == [10, 26]
    assert (d['rewards'][d['masks'] == 1] == -1).all()
    assert s['episodes'] == 3 and s['successes'] == 2 and s['counts']['missing'] == 0
    assert s['control_dt'] == pytest.approx(0.05)  # commands at 20 Hz
    doc = json.loads((tmp_path / 'd.json').read_text())
    assert doc['mapping']['observations'] == ['/arm/joint_states:position']
    assert doc['bags'][0]['types']['/arm/command'] == 'std_msgs/msg/Float64MultiArray'
    assert len(next(iter(doc['bags'][0]['files'].values()))) == 64  # a sha256 per bag file


def test_several_fields_concatenate_in_order_and_nested_messages_flatten(bag, tmp_path):
    m = _mapping(
        observations=[
            parse_field('/arm/joint_states:velocity[0:2]'),
            parse_field('/arm/base:linear'),
            parse_field('/arm/joint_states:position[2]'),
        ]
    )
    convert_topics([str(bag)], m, str(tmp_path / 'd.npz'), log=lambda *_: None)
    d = _load(tmp_path / 'd.npz')
    assert d['observations'].shape[1] == 2 + 3 + 1
    assert np.allclose(d['observations'][1], [0, -5, 1, 2, 5, 0.5])


def test_episode_gap_rate_and_labels_file(bag, tmp_path):
    """--rate 40 over commands at 20 Hz: a step every 25 ms holding the latest command, until it
    is older than --max-age (30 ms here: one step past an episode's last command); the 5 s gaps
    split the episodes (--episode-gap 1); the labels file gives their success."""
    labels = tmp_path / 'labels.yaml'
    labels.write_text('[false, true, false]\n')
    m = _mapping(
        episode_topic='',
        episode_gap_s=1.0,
        success_topic='',
        labels=str(labels),
        rate_hz=40.0,
        max_age_s=0.03,
    )
    s = convert_topics([str(bag)], m, str(tmp_path / 'd.npz'), log=lambda *_: None)
    d = _load(tmp_path / 'd.npz')
    assert s['episodes'] == 3 and s['successes'] == 1
    lengths = [2 * 12, 2 * 9, 2 * 7 - 1]  # the last episode ends with the bag's last command
    assert list(np.flatnonzero(d['terminals'])) == list(np.cumsum(lengths) - 1)
    assert list(np.flatnonzero(d['masks'] == 0)) == [lengths[0] + lengths[1] - 2]
    assert s['counts']['no_recent_action'] > 0
    assert np.allclose(d['actions'][1], d['actions'][0])  # 25 ms: the command at 0 ms still holds


def test_a_yaml_mapping_and_the_command_line(bag, tmp_path, capsys):
    mp = tmp_path / 'map.yaml'
    mp.write_text(
        'observations: [/arm/joint_states:position, /arm/joint_states:velocity]\n'
        'action: /arm/command:data\nepisode_topic: /arm/episode\nsuccess_topic: /arm/success\n'
    )
    assert (
        data_main(
            [
                'from-bags',
                str(bag),
                '--mapping',
                str(mp),
                '--val',
                '0.34',
                '--out',
                str(tmp_path / 'y.npz'),
            ]
        )
        == 0
    )
    assert _load(tmp_path / 'y.npz')['observations'].shape[1] == 6
    assert (tmp_path / 'y-val.npz').exists()
    assert (
        data_main(
            [
                'from-bags',
                str(bag),
                '--observation',
                '/arm/joint_states:position',
                '--action',
                '/arm/command:data',
                '--episode-gap',
                '1',
                '--success',
                '/arm/success',
                '--out',
                str(tmp_path / 'c.npz'),
            ]
        )
        == 0
    )
    assert json.loads((tmp_path / 'c.json').read_text())['episodes'] == 3


@pytest.mark.parametrize(
    'change,words',
    [
        (dict(action=parse_field('/arm/nothing:data')), 'no topic /arm/nothing in the bag'),
        (dict(action=parse_field('/arm/command:datum')), "has no field 'datum' (its fields: "),
        (dict(observations=[parse_field('/arm/joint_states:name')]), 'not a number'),
        (dict(observations=[parse_field('/arm/joint_states:header')]), 'not a number'),
        (dict(success_topic='/arm/joint_states'), 'success messages must be std_msgs/Bool'),
    ],
)
def test_bad_mappings_are_one_line_and_write_nothing(bag, tmp_path, change, words):
    with pytest.raises(TopicsError) as e:
        convert_topics([str(bag)], _mapping(**change), str(tmp_path / 'd.npz'), log=lambda *_: None)
    assert words in str(e.value) and '\n' not in str(e.value)
    assert list(tmp_path.iterdir()) == []


def test_an_episode_without_a_label_is_refused(tmp_path):
    bag = write_bag(tmp_path / 'b', EPS)
    labels = tmp_path / 'l.json'
    labels.write_text('[true, false]')
    with pytest.raises(TopicsError, match=r'episode 2 \(7 steps\) has no label'):
        convert_topics(
            [str(bag)],
            _mapping(success_topic='', labels=str(labels)),
            str(tmp_path / 'd.npz'),
            log=lambda *_: None,
        )
    assert not (tmp_path / 'd.npz').exists()


def test_a_field_whose_length_changes_is_refused(tmp_path):
    def longer_command(w, ts, t):
        F64 = ts.types['std_msgs/msg/Float64MultiArray']
        Layout = ts.types['std_msgs/msg/MultiArrayLayout']
        conn = next(c for c in w.connections if c.topic == '/arm/command')
        w.write(
            conn,
            t + MS,
            ts.serialize_cdr(
                F64(layout=Layout(dim=[], data_offset=0), data=np.zeros(3)), F64.__msgtype__
            ),
        )

    bag = write_bag(tmp_path / 'b', EPS[:1], extra=longer_command)
    with pytest.raises(TopicsError, match='3 values at one message, 2 before'):
        convert_topics([str(bag)], _mapping(), str(tmp_path / 'd.npz'), log=lambda *_: None)


def test_cli_errors_are_one_line(bag, tmp_path, capsys):
    rc = data_main(
        [
            'from-bags',
            str(bag),
            '--observation',
            'joint_states:position',
            '--action',
            '/arm/command:data',
            '--success',
            '/arm/success',
            '--out',
            str(tmp_path / 'd.npz'),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and 'the topic must start with /' in err[0], err
