"""Any robot's bags -> a dataset: standard ROS 2 messages on the user's own topics, no simulator.

    laser-data from-bags BAGS --observation /arm/joint_states:position \\
        --observation /arm/joint_states:velocity --action /arm/command:data \\
        [--episode-topic /arm/episode | --episode-gap 2.0] [--success /arm/success | --labels F] \\
        [--rate 20] [--val 0.1] --out data/mine.npz          (or --mapping mapping.yaml)

Reading: rosbags' ``AnyReader`` (rosbag2 directories, MCAP or SQLite; a bag cut short by a crash:
``laser-bag recover`` it first), each message decoded with the definitions the bag carries, else
rosbags' ROS 2 Jazzy typestore. A field is ``TOPIC:PATH``: ``PATH`` a dotted attribute path
(``position``, ``pose.position``, ``twist.linear.x``), optionally ending in ``[i]`` or ``[i:j]``;
empty, the whole message. A numeric array gives its values, a number one value, a nested message
all its numeric fields in declaration order (``Pose``: position x, y, z, orientation x, y, z,
w); a ``header`` inside a message is skipped. Several ``--observation`` fields are concatenated in
the order given. Times are the bag's receive times (``log time``), the one clock every topic
shares.

Steps: one per action message, or with ``--rate HZ`` one every ``1/HZ`` s from the first action
to the last, each taking the latest action at or before it. Each step's observation is, per
field, the latest sample at or before the step's time: a step with no sample yet of some field
is dropped (``missing``); one whose sample is older than ``max_age_s`` (default: two step periods,
or two ``control_dt_s`` where that is longer)
is kept and counted (``stale``).

Episodes: a gap of more than ``--episode-gap`` seconds between two steps starts a new one;
``--episode-topic T``: each message on ``T`` starts a new one (steps before the first are
dropped, counted); neither: each bag is one episode. Success per episode: the last message on
``--success T`` (a ``std_msgs/Bool``, or any message whose ``data`` is a bool) received during
the episode, or ``--labels FILE`` (YAML or JSON: a list of booleans, one per episode in the order
of the bags, or a mapping of bag name to such a list). An episode without a label is an error.

Rewards (sparse, OGBench's convention ``r = success - 1``): every transition -1 with mask 1,
except the last transition of a successful episode, which has reward 0 and mask 0 (the task is
done there). A failed episode ends with mask 1: a time-out, not a terminal. An episode of ``L``
steps is ``L`` rows (``observations``, ``actions``, ``rewards``, ``masks``, ``terminals`` True on
the last row); its last row's transition has no next observation and is dropped at load.

Refused with one line, nothing written: an unknown topic (the bag's topics are listed), a field
the message type lacks (its fields are listed), a non-numeric field, a field whose length changes,
an episode without a label, no step at all. Beside ``FILE.npz`` (and ``FILE-val.npz`` with
``--val``), ``FILE.json`` records the mapping, each bag's files with their sha256, the counts and
``control_dt`` (``--control-dt``, else the median step period: what the trainer gives the policy's
chunks).
"""

from __future__ import annotations

import bisect
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from laser_train.data.digest import file_sha256

__all__ = ['FieldSpec', 'Mapping', 'TopicsError', 'convert_topics', 'parse_field']


class TopicsError(ValueError):
    """A bag or a mapping the converter refuses; the message is one line."""


_SLICE = re.compile(r'^(?P<path>[A-Za-z0-9_.]*?)(\[(?P<a>-?\d*)(?P<colon>:?)(?P<b>-?\d*)\])?$')


@dataclass(frozen=True)
class FieldSpec:
    """``TOPIC:PATH[slice]``: where one stream of numbers comes from."""

    topic: str
    path: tuple[str, ...]
    index: slice | int | None = None
    text: str = ''


def parse_field(text: str) -> FieldSpec:
    """``'/arm/joint_states:position'`` -> FieldSpec; TopicsError for a malformed one."""
    if ':' not in text:
        raise TopicsError(f'{text!r}: a field is TOPIC:PATH (e.g. /joint_states:position)')
    topic, _, rest = text.partition(':')
    if not topic.startswith('/'):
        raise TopicsError(f'{text!r}: the topic must start with /')
    m = _SLICE.match(rest.strip())
    if m is None:
        raise TopicsError(f'{text!r}: the path must be dotted names, optionally [i] or [i:j]')
    path = tuple(p for p in m['path'].split('.') if p)
    index: slice | int | None = None
    if m.group(2):
        a, b = m['a'], m['b']
        if m['colon']:
            index = slice(int(a) if a else None, int(b) if b else None)
        elif a:
            index = int(a)
        else:
            raise TopicsError(f'{text!r}: an empty index []')
    return FieldSpec(topic, path, index, text)


@dataclass
class Mapping:
    """Which topics and fields become observations and actions, and how episodes and their
    success are told (the command line's flags, or a YAML file of the same names)."""

    observations: list[FieldSpec]
    action: FieldSpec
    episode_topic: str = ''
    episode_gap_s: float = 0.0
    success_topic: str = ''
    labels: str = ''
    rate_hz: float = 0.0
    max_age_s: float = 0.0  # 0 -> two step periods
    # the robot's control period; 0 -> the median step period of the bags (a lockstep
    # simulation steps faster than its own clock: give its period here)
    control_dt_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.observations:
            raise TopicsError('at least one --observation TOPIC:FIELD is needed')
        if self.episode_topic and self.episode_gap_s:
            raise TopicsError('--episode-topic and --episode-gap exclude each other')
        if bool(self.success_topic) == bool(self.labels):
            raise TopicsError('give the episodes\' success by one of --success TOPIC or --labels')
        for name in ('episode_gap_s', 'rate_hz', 'max_age_s', 'control_dt_s'):
            v = getattr(self, name)
            if not (np.isfinite(v) and 0 <= v <= 1e6):
                raise TopicsError(f'{name} must be a finite number of seconds or Hz >= 0, got {v}')

    def to_json(self) -> dict[str, Any]:
        return {
            'observations': [f.text for f in self.observations],
            'action': self.action.text,
            'episode_topic': self.episode_topic,
            'episode_gap_s': self.episode_gap_s,
            'success_topic': self.success_topic,
            'labels': self.labels,
            'rate_hz': self.rate_hz,
            'max_age_s': self.max_age_s,
            'control_dt_s': self.control_dt_s,
        }

    @classmethod
    def from_yaml(cls, path: str) -> 'Mapping':
        import yaml

        try:
            doc = yaml.safe_load(Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as e:
            raise TopicsError(
                f'{path}: cannot read the mapping ({str(e).splitlines()[0]})'
            ) from None
        known = {
            'observations',
            'action',
            'episode_topic',
            'episode_gap_s',
            'success_topic',
            'labels',
            'rate_hz',
            'max_age_s',
            'control_dt_s',
        }
        unknown = sorted(set(doc) - known) if isinstance(doc, dict) else ['(not a mapping)']
        if unknown:
            raise TopicsError(
                f'{path}: unknown key(s) {", ".join(unknown)}; known: {", ".join(sorted(known))}'
            )
        obs = doc.get('observations') or []
        obs = [obs] if isinstance(obs, str) else list(obs)
        if 'action' not in doc:
            raise TopicsError(f'{path}: no action: TOPIC:FIELD')
        return cls(
            observations=[parse_field(str(o)) for o in obs],
            action=parse_field(str(doc['action'])),
            **{k: doc[k] for k in known - {'observations', 'action'} if k in doc},
        )


# ------------------------------------------------------------------ numbers out of messages
def _numbers(value: Any, where: str) -> list[float]:
    """A message field's numbers (see the module doc); TopicsError for anything else."""
    if isinstance(value, (bool, np.bool_)):
        return [float(value)]
    if isinstance(value, (int, float, np.integer, np.floating)):
        return [float(value)]
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in 'biuf':
            raise TopicsError(f'{where} is an array of {value.dtype}, not numbers')
        return [float(x) for x in value.ravel()]
    if hasattr(value, '__msgtype__'):
        out: list[float] = []
        for name in getattr(value, '__dataclass_fields__', {}):
            if name in ('header', '__msgtype__'):
                continue
            out += _numbers(getattr(value, name), f'{where}.{name}')
        return out
    if isinstance(value, (list, tuple)):
        if value and hasattr(value[0], '__msgtype__'):
            raise TopicsError(f'{where} is a list of messages: name a field of one of them')
        return [x for v in value for x in _numbers(v, where)]
    raise TopicsError(f'{where} is {type(value).__name__} ({str(value)[:40]!r}), not a number')


def field_values(msg: Any, spec: FieldSpec, msgtype: str) -> list[float]:
    value = msg
    for i, name in enumerate(spec.path):
        if not hasattr(value, name):
            fields = [f for f in getattr(value, '__dataclass_fields__', {}) if f != '__msgtype__']
            at = '.'.join(spec.path[:i]) or msgtype
            raise TopicsError(
                f'{spec.text}: {at} has no field {name!r} (its fields: {", ".join(fields)})'
            )
        value = getattr(value, name)
    nums = _numbers(value, spec.text)
    if spec.index is not None:
        try:
            nums = nums[spec.index] if isinstance(spec.index, slice) else [nums[spec.index]]
        except IndexError:
            raise TopicsError(f'{spec.text}: index out of range ({len(nums)} values)') from None
    return nums


# ------------------------------------------------------------------ one bag
@dataclass
class Stream:
    """One field's samples: times (ns, ascending) and values (n, width)."""

    times: list[int] = field(default_factory=list)
    values: list[list[float]] = field(default_factory=list)

    def at_or_before(self, t: int) -> int:
        """Index of the latest sample at or before ``t`` (-1: none)."""
        return bisect.bisect_right(self.times, t) - 1


def read_bag(path: str, mapping: Mapping) -> dict[str, Any]:
    """The streams of one bag: each observation field, the action, the episode markers and the
    success messages."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    specs = {'action': mapping.action, **{f'obs{i}': f for i, f in enumerate(mapping.observations)}}
    wanted = {s.topic for s in specs.values()} | {mapping.episode_topic, mapping.success_topic}
    wanted.discard('')
    try:
        reader = AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY))
        reader.open()
    except Exception as e:  # noqa: BLE001  (rosbags' own errors for a missing or cut bag)
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise TopicsError(
            f'{path}: cannot read the bag ({first}); a bag cut short by a crash: '
            'laser-bag recover it first'
        ) from None
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        missing = sorted(wanted - set(topics))
        if missing:
            listed = ', '.join(sorted(topics))
            raise TopicsError(f'{path}: no topic {missing[0]} in the bag (its topics: {listed})')
        streams = {k: Stream() for k in specs}
        markers: list[int] = []
        success: list[tuple[int, bool]] = []
        conns = [c for c in reader.connections if c.topic in wanted]
        for conn, t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            for key, spec in specs.items():
                if spec.topic == conn.topic:
                    _append(streams[key], t, field_values(msg, spec, conn.msgtype), spec)
            if conn.topic == mapping.episode_topic:
                markers.append(int(t))
            if conn.topic == mapping.success_topic:
                success.append((int(t), _bool_of(msg, conn.msgtype, mapping.success_topic)))
    finally:
        reader.close()
    return {'streams': streams, 'markers': markers, 'success': success, 'types': topics}


def _append(stream: Stream, t: int, values: list[float], spec: FieldSpec) -> None:
    if stream.values and len(values) != len(stream.values[0]):
        raise TopicsError(
            f'{spec.text}: {len(values)} values at one message, {len(stream.values[0])} before: '
            'a field whose length changes cannot be a fixed-size input'
        )
    if not values:
        raise TopicsError(f'{spec.text}: an empty field')
    stream.times.append(int(t))
    stream.values.append(values)


def _bool_of(msg: Any, msgtype: str, topic: str) -> bool:
    v = getattr(msg, 'data', None)
    if not isinstance(v, (bool, np.bool_)):
        raise TopicsError(
            f'{topic}: success messages must be std_msgs/Bool (or a bool data), got {msgtype}'
        )
    return bool(v)


# ------------------------------------------------------------------ steps and episodes
def bag_steps(bag: dict[str, Any], mapping: Mapping, counts: dict[str, int]) -> dict[str, Any]:
    """Step times, observations and actions of one bag (the module doc's alignment rule)."""
    streams = bag['streams']
    act = streams['action']
    if not act.times:
        return {'times': np.zeros(0, np.int64), 'obs': None, 'act': None}
    act_period = int(np.median(np.diff(act.times))) if len(act.times) > 1 else int(1e9)
    if mapping.rate_hz > 0:
        period = int(round(1e9 / mapping.rate_hz))
        times = list(range(act.times[0], act.times[-1] + 1, period))
    else:
        times, period = list(act.times), act_period
    period = max(period, int(mapping.control_dt_s * 1e9))  # the robot's own, where given
    max_age = int(mapping.max_age_s * 1e9) if mapping.max_age_s > 0 else 2 * max(period, act_period)
    obs_keys = [k for k in streams if k.startswith('obs')]
    rows_t, rows_o, rows_a = [], [], []
    for t in times:
        ia = act.at_or_before(t)
        idx = [streams[k].at_or_before(t) for k in obs_keys]
        if ia < 0 or min(idx) < 0:
            counts['missing'] += 1
            continue
        if t - act.times[ia] > max_age:  # resampled into a pause of the commands: no step
            counts['no_recent_action'] += 1
            continue
        if any(t - streams[k].times[i] > max_age for k, i in zip(obs_keys, idx)):
            counts['stale'] += 1
        rows_t.append(t)
        rows_o.append([x for k, i in zip(obs_keys, idx) for x in streams[k].values[i]])
        rows_a.append(act.values[ia])
    return {
        'times': np.asarray(rows_t, np.int64),
        'obs': np.asarray(rows_o, np.float32),
        'act': np.asarray(rows_a, np.float32),
    }


def split_episodes(
    steps: dict[str, Any], bag: dict[str, Any], mapping: Mapping, counts: dict[str, int]
) -> list[tuple[int, int, int, int]]:
    """``[(first row, end row, start time, end time)]`` of each episode of one bag."""
    t = steps['times']
    if len(t) == 0:
        return []
    if mapping.episode_topic:
        marks = sorted(bag['markers'])
        if not marks:
            raise TopicsError(f'no message on {mapping.episode_topic}: no episode starts')
        which = np.searchsorted(marks, t, side='right') - 1  # -1: before the first marker
        counts['before_first_episode'] += int((which < 0).sum())
        bounds = []
        for e in range(len(marks)):
            rows = np.flatnonzero(which == e)
            if len(rows):
                end_t = marks[e + 1] if e + 1 < len(marks) else _END
                bounds.append((int(rows[0]), int(rows[-1]) + 1, marks[e], end_t))
        return bounds
    cuts = [0]
    if mapping.episode_gap_s > 0:
        gaps = np.flatnonzero(np.diff(t) > mapping.episode_gap_s * 1e9) + 1
        cuts += [int(g) for g in gaps]
    cuts.append(len(t))
    return [
        (a, b, int(t[a]), int(t[b]) if b < len(t) else _END) for a, b in zip(cuts[:-1], cuts[1:])
    ]


_END = 2**63 - 1  # the last episode's success may come after its last step: until the bag ends


def episode_label(bag: dict[str, Any], start_t: int, end_t: int) -> bool | None:
    got = [v for (t, v) in bag['success'] if start_t <= t < end_t]
    return got[-1] if got else None


def load_labels(path: str, bag_names: list[str]) -> dict[str, list[bool]] | list[bool]:
    import yaml

    try:
        doc = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError) as e:
        raise TopicsError(f'{path}: cannot read the labels ({str(e).splitlines()[0]})') from None
    if isinstance(doc, list) and all(isinstance(x, bool) for x in doc):
        return doc
    if isinstance(doc, dict) and all(
        isinstance(v, list) and all(isinstance(x, bool) for x in v) for v in doc.values()
    ):
        unknown = sorted(set(doc) - set(bag_names))
        if unknown:
            raise TopicsError(f'{path}: labels for {unknown[0]!r}, which is not one of the bags')
        return doc
    raise TopicsError(f'{path}: labels must be a list of true/false, or bag name -> such a list')


# ------------------------------------------------------------------ the whole conversion
def collect(
    bags: list[str], mapping: Mapping, log: Callable[[str], None]
) -> tuple[list[dict[str, np.ndarray]], dict[str, Any], list[dict[str, Any]]]:
    """The episodes of every bag, the counts and one record per bag."""
    counts = {'missing': 0, 'stale': 0, 'no_recent_action': 0, 'before_first_episode': 0}
    names = [Path(b).name for b in bags]
    labels = load_labels(mapping.labels, names) if mapping.labels else None
    flat = iter(labels) if isinstance(labels, list) else None
    episodes, records, widths = [], [], None
    for path, name in zip(bags, names):
        bag = read_bag(path, mapping)
        steps = bag_steps(bag, mapping, counts)
        if steps['obs'] is not None and len(steps['obs']):
            w = (steps['obs'].shape[1], steps['act'].shape[1])
            if widths is not None and w != widths:
                raise TopicsError(
                    f'{path}: observations/actions of {w}, the first bag had {widths}'
                )
            widths = w
        spans = split_episodes(steps, bag, mapping, counts)
        mine = labels.get(name) if isinstance(labels, dict) else None
        for k, (a, b, t0, t1) in enumerate(spans):
            if labels is None:
                ok = episode_label(bag, t0, t1)
            elif flat is not None:
                ok = next(flat, None)
            else:
                ok = mine[k] if mine is not None and k < len(mine) else None
            if ok is None:
                how = f'no message on {mapping.success_topic}' if labels is None else 'no label'
                raise TopicsError(f'{path}: episode {k} ({b - a} steps) has {how}')
            episodes.append(
                {
                    'obs': steps['obs'][a:b],
                    'act': steps['act'][a:b],
                    'times': steps['times'][a:b],
                    'success': ok,
                }
            )
        records.append(
            {
                'path': str(path),
                'files': {
                    str(p.name): file_sha256(str(p))
                    for p in sorted(Path(path).glob('*'))
                    if p.suffix in ('.mcap', '.db3')
                }
                if Path(path).is_dir()
                else {Path(path).name: file_sha256(str(path))},
                'episodes': len(spans),
                'steps': int(sum(b - a for a, b, _, _ in spans)),
                'types': {t: bag['types'][t] for t in sorted(bag['types'])},
            }
        )
        log(f'{path}: {len(spans)} episode(s), {records[-1]["steps"]} steps')
    if isinstance(labels, list) and next(flat, None) is not None:
        raise TopicsError(f'{mapping.labels}: more labels than the {len(episodes)} episodes')
    if not episodes:
        raise TopicsError('no step in the bags: no action message with an observation before it')
    return episodes, counts, records


def episode_rows(episodes: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """The dataset arrays of ``episodes`` (the module doc's reward convention)."""
    obs = np.concatenate([e['obs'] for e in episodes])
    act = np.concatenate([e['act'] for e in episodes])
    rewards = np.full(len(obs), -1.0, np.float32)
    masks = np.ones(len(obs), np.float32)
    terminals = np.zeros(len(obs), bool)
    row = 0
    for e in episodes:
        n = len(e['obs'])
        terminals[row + n - 1] = True
        if e['success'] and n >= 2:  # the transition into the last observation completes it
            rewards[row + n - 2] = 0.0
            masks[row + n - 2] = 0.0
        row += n
    return {
        'observations': obs,
        'actions': act,
        'rewards': rewards,
        'masks': masks,
        'terminals': terminals,
    }


def convert_topics(
    bags: list[str],
    mapping: Mapping,
    out: str,
    *,
    val: float = 0.0,
    argv: list[str] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Write ``out`` (+ ``-val.npz`` with ``val``) and ``out``.json; returns the summary."""
    from laser_train.data.from_bags import val_count
    from laser_train.data.generate import write_npz
    from laser_train.data.load import val_path_for

    if not out.endswith('.npz'):
        raise TopicsError(f'{out}: the output must be a .npz file')
    paths = {'train': out, 'val': val_path_for(out), 'json': out[: -len('.npz')] + '.json'}
    for p in paths.values():
        if os.path.exists(p):
            raise TopicsError(f'{p} already exists; remove it or choose another --out')
    episodes, counts, records = collect(bags, mapping, log)
    n_val = val_count(len(episodes), val)
    if n_val >= len(episodes):
        raise TopicsError(f'--val {val} leaves no training episode of {len(episodes)}')
    splits = {'train': episodes[: len(episodes) - n_val], 'val': episodes[len(episodes) - n_val :]}
    for name, eps in splits.items():
        if eps:
            write_npz(paths[name], episode_rows(eps))
    for what in ('missing', 'stale', 'no_recent_action', 'before_first_episode'):
        if counts[what]:
            log(f'{counts[what]} step(s) {what.replace("_", " ")} ({_WHY[what]})')
    summary = {
        'command': argv,
        'source': 'topics',
        'mapping': mapping.to_json(),
        'bags': records,
        'episodes': len(episodes),
        'successes': int(sum(e['success'] for e in episodes)),
        'train_episodes': len(splits['train']),
        'val_episodes': len(splits['val']),
        'steps': int(sum(len(e['obs']) for e in episodes)),
        'observation_dim': int(episodes[0]['obs'].shape[1]),
        'action_dim': int(episodes[0]['act'].shape[1]),
        'counts': counts,
        # seconds per step (the median within episodes): a served chunk's time_from_start
        'control_dt': mapping.control_dt_s or _median_period(episodes),
        'rewards': 'r = -1, mask 1; the last transition of a successful episode: r = 0, mask 0',
        'sha256': {k: file_sha256(paths[k]) for k in ('train', 'val') if os.path.exists(paths[k])},
    }
    Path(paths['json']).write_text(json.dumps(summary, indent=2))
    return summary


def _median_period(episodes: list[dict[str, Any]]) -> float:
    gaps = np.concatenate([np.diff(e['times']) for e in episodes if len(e['times']) > 1] or [[]])
    return float(np.median(gaps) / 1e9) if len(gaps) else 0.05


_WHY = {
    'missing': 'dropped: no sample of some observation field at or before them',
    'stale': 'kept: an observation field older than max_age_s',
    'before_first_episode': 'dropped: before the first message on the episode topic',
    'no_recent_action': 'dropped: --rate steps in a pause of the actions, longer than max_age_s',
}
