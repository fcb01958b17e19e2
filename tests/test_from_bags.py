"""Recordings become training data: `laser-data from-bags` turns rollout bags into an
OGBench-layout dataset whose transitions are exactly what the bridge stepped, and `laser-data
merge` mixes it with another dataset.

Fast tests: bags written without ROS from a real MuJoCo Simulation (the bridge's own simulation
logic; the /sim/step values as the bridge formats them). The round trip test records a real
`laser-rollout` of the shipped policy (real rclpy nodes, real MCAP) and checks every transition
against the bag, read independently with rosbags."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from laser_ros.topics import TOPIC_TYPES
from laser_train.data.cli import main as data_main
from support.synth_bags import Encoder
from sim_bridge.bag import BagWriter
from sim_bridge.bridge.reports import format_action

pytestmark = [pytest.mark.train]

REPO = Path(__file__).resolve().parents[1]
ENV = 'cube-single-play-singletask-task2-v0'
SHIPPED = REPO / 'laser_ros' / 'policies' / 'cube-single-play-task2'


def step_values(rec) -> dict[str, str]:
    """/sim/step's values for a StepRecord, as the bridge publishes them."""
    vals = {
        'episode': str(rec.episode),
        'step': str(rec.step),
        'reward': repr(float(rec.reward)),
        'success': str(int(rec.success)),
        'terminated': str(int(rec.terminated)),
        'truncated': str(int(rec.truncated)),
        'obs_stamp_ns': str(rec.obs_stamp_ns),
        'chunk_index': str(rec.chunk_index),
        'action_source': rec.action_source,
        'action': format_action(rec.action),
    }
    vals.update({k: format_action(v) for k, v in rec.state.items()})
    return vals


def sim_bag(
    path: Path,
    episodes: int = 2,
    *,
    seed: int = 3,
    env: str = ENV,
    max_steps: int = 40,
    cut_last: bool = False,
    holds: tuple[int, ...] = (5,),
    drop_state: bool = False,
    repeat_episode: bool = False,
    bad_reward_at: int = 0,
) -> dict:
    """A bag of ``episodes`` short episodes of a real Simulation with random actions (step
    ``holds`` of each episode: the bridge's zero hold). Episodes end (truncated, as a time limit
    does) after ``max_steps``; ``cut_last``: the last episode stops mid-way with no summary (a
    killed bridge). Returns the ground truth: per episode the observations, actions, holds and
    the bridge's rewards/successes."""
    from sim_bridge.bridge.simulation import Simulation

    sim = Simulation(env, seed=seed, episodes=episodes)
    rng = np.random.default_rng(seed)
    enc, w = Encoder(), BagWriter(path)
    for t in ('/sim/step', '/sim/episode', '/laser/observation'):
        w.add_topic(t, TOPIC_TYPES[t])
    log, truth = 1_000, []
    for ei in range(episodes):
        obs = [sim.reset().copy()]
        w.write('/laser/observation', enc.observation(sim.stamp_ns, sim.frame_id, obs[0]), log)
        ep = {'obs': obs, 'actions': [], 'holds': [], 'rewards': [], 'successes': [], 'qpos': []}
        n = max_steps // 2 if cut_last and ei == episodes - 1 else max_steps
        for k in range(1, n + 1):
            hold = k in holds
            a = np.zeros(sim.action_dim) if hold else rng.uniform(-1, 1, sim.action_dim)
            rec = sim.step(
                a, obs_stamp_ns=0, chunk_index=0, source='timeout_hold' if hold else 'policy'
            )
            if k == max_steps and not rec.done:  # a time limit: close the episode like the env
                rec.truncated = True
                sim.summary.length, sim.summary.end_stamp_ns = k, sim.stamp_ns
                sim.summaries.append(sim.summary)
                sim.needs_reset = True
            vals = step_values(rec)
            if ei == 0 and k == bad_reward_at:  # a reward the env did not compute
                vals['reward'] = '0.0'
            if drop_state:
                for key in rec.state:
                    vals.pop(key)
            log += 1000
            w.write('/sim/step', enc.diag(rec.stamp_ns, [(0, 'sim_bridge/step', '', vals)]), log)
            if repeat_episode and ei == 1:  # a second run's steps under the same numbers
                w.write(
                    '/sim/step', enc.diag(rec.stamp_ns + 1, [(0, 'sim_bridge/step', '', vals)]), log
                )
            ep['obs'].append(sim.obs.copy())
            ep['actions'].append(rec.action.copy())
            ep['holds'].append(hold)
            ep['rewards'].append(rec.reward)
            ep['successes'].append(rec.success)
            if rec.done:
                break
        if sim.needs_reset:
            s = sim.summaries[-1]
            w.write(
                '/sim/episode',
                enc.diag(s.end_stamp_ns, [(0, 'sim_bridge/episode', '', s.as_strings())]),
                log + 500,
            )
        truth.append(ep)
    w.close()
    return {'episodes': truth}


@pytest.fixture(scope='module')
def two_bags(tmp_path_factory):
    root = tmp_path_factory.mktemp('bags')
    a = sim_bag(root / 'a', episodes=2, seed=3)
    b = sim_bag(root / 'b', episodes=2, seed=11, cut_last=True)
    return root, a, b


def run_cli(*args: str, capsys) -> tuple[int, dict | None, str]:
    rc = data_main(list(args))
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if out.strip() else None), err


def test_converted_transitions_are_what_the_simulation_stepped(two_bags, tmp_path, capsys):
    from laser_train.data.load import load_task

    root, a, b = two_bags
    out = tmp_path / 'rec.npz'
    rc, s, err = run_cli(
        'from-bags', str(root / 'a'), str(root / 'b'), '--out', str(out), capsys=capsys
    )
    assert rc == 0, err
    # b's last episode was cut short: skipped, one line naming it; the other three converted
    assert s['train_episodes'] == 3 and s['episodes_skipped'] == 1 and s['val_episodes'] == 0
    skipped = [ln for ln in err.splitlines() if 'skipped' in ln]
    assert len(skipped) == 1 and 'episode 1' in skipped[0] and 'cut short' in skipped[0]
    eps = a['episodes'] + b['episodes'][:1]
    assert s['hold_actions'] == 3 and s['transitions_train'] == sum(len(e['actions']) for e in eps)
    assert s['reward_check'] == {
        'steps': s['transitions_train'],
        'reward_mismatches': 0,
        'success_mismatches': 0,
    }

    raw = np.load(out)
    _, train, val = load_task(ENV, dataset_path=str(out))  # OGBench's own loader and relabelling
    assert val is None
    o = 0
    for e in eps:
        L = len(e['actions'])
        obs = np.asarray(e['obs'], dtype=np.float32)
        np.testing.assert_array_equal(train['observations'][o : o + L], obs[:-1])
        np.testing.assert_array_equal(train['next_observations'][o : o + L], obs[1:])
        np.testing.assert_array_equal(train['actions'][o : o + L], np.asarray(e['actions']))
        assert train['terminals'][o + L - 1] == 1 and not train['terminals'][o : o + L - 1].any()
        # OGBench rewards transition k by the state it leaves, as the env's step does
        np.testing.assert_array_equal(train['rewards'][o : o + L], e['rewards'])
        o += L
    assert o == len(train['observations'])
    rows = np.flatnonzero(raw['hold_actions'])
    assert len(rows) == 3 and not raw['actions'][rows].any()


def test_provenance_names_bags_with_sha256_and_counts(two_bags, tmp_path, capsys):
    import hashlib

    root, _, _ = two_bags
    out = tmp_path / 'rec.npz'
    rc, s, err = run_cli(
        'from-bags',
        str(root / 'a'),
        str(root / 'b'),
        '--out',
        str(out),
        '--val',
        '0.3',
        capsys=capsys,
    )
    assert rc == 0, err
    assert s['train_episodes'] == 2 and s['val_episodes'] == 1
    assert (tmp_path / 'rec-val.npz').is_file()
    meta = json.loads((tmp_path / 'rec.json').read_text())
    assert meta['command'][:2] == ['laser-data', 'from-bags']
    bag_b = meta['bags'][1]
    mcap = next((root / 'b').glob('*.mcap'))
    assert bag_b['files'][0]['sha256'] == hashlib.sha256(mcap.read_bytes()).hexdigest()
    assert bag_b['used'] == [0] and len(bag_b['skipped']) == 1
    assert [e['split'] for e in meta['episodes']] == ['train', 'train', 'val']
    assert meta['sha256']['rec.npz'] == hashlib.sha256(out.read_bytes()).hexdigest()
    # nothing is written over an existing dataset
    before = out.read_bytes()
    rc, _, err = run_cli('from-bags', str(root / 'a'), '--out', str(out), capsys=capsys)
    assert rc == 2 and 'already exists' in err and len(err.strip().splitlines()) == 1
    assert out.read_bytes() == before


# slow: more bag conversions; the transition-by-transition check and the merge stay
@pytest.mark.slow
def test_other_env_stateless_and_mixed_bags_are_refused_with_one_line(two_bags, tmp_path, capsys):
    root, _, _ = two_bags
    sim_bag(tmp_path / 'other', episodes=1, env='cube-single-play-singletask-task1-v0')
    sim_bag(tmp_path / 'nostate', episodes=1, drop_state=True)
    sim_bag(tmp_path / 'mixed', episodes=2, repeat_episode=True)
    out = tmp_path / 'rec.npz'
    rc, s, err = run_cli(
        'from-bags',
        str(root / 'a'),
        str(tmp_path / 'other'),
        str(tmp_path / 'nostate'),
        str(tmp_path / 'mixed'),
        '--out',
        str(out),
        capsys=capsys,
    )
    assert rc == 0, err
    refused = [ln for ln in err.splitlines() if 'refused' in ln]
    assert len(refused) == 3, err
    assert 'recorded in cube-single-play-singletask-task1-v0' in refused[0]
    assert 'carries no state' in refused[1]
    assert 'mixed sources' in refused[2]
    assert s['bags_refused'] == 3 and s['train_episodes'] == 2
    # only refused bags: nothing to write, one line, no file
    rc, _, err = run_cli(
        'from-bags', str(tmp_path / 'nostate'), '--out', str(tmp_path / 'x.npz'), capsys=capsys
    )
    assert rc == 2 and 'nothing to write' in err.splitlines()[-1]
    assert not (tmp_path / 'x.npz').exists()
    # a task whose rewards read state the bridge does not record: one line, no traceback
    scene = 'scene-play-singletask-task1-v0'
    rc, _, err = run_cli(
        'from-bags',
        str(root / 'a'),
        '--env',
        scene,
        '--out',
        str(tmp_path / 's.npz'),
        capsys=capsys,
    )
    assert rc == 2 and 'Traceback' not in err, err
    assert (
        err.strip()
        .splitlines()[-1]
        .endswith(
            'needs button_states, which the bridge does not record; from-bags converts cube tasks'
        )
    )
    assert not (tmp_path / 's.npz').exists()


def test_merge_states_proportions_and_loads(two_bags, tmp_path, capsys):
    from laser_train.data.load import load_task

    root, _, _ = two_bags
    a, b = tmp_path / 'a.npz', tmp_path / 'b.npz'
    assert run_cli('from-bags', str(root / 'a'), '--out', str(a), capsys=capsys)[0] == 0
    assert run_cli('from-bags', str(root / 'b'), '--out', str(b), capsys=capsys)[0] == 0
    mix = tmp_path / 'mix.npz'
    rc, s, err = run_cli(
        'merge',
        str(a),
        str(b),
        '--env',
        ENV,
        '--out',
        str(mix),
        '--repeat',
        '1',
        '3',
        capsys=capsys,
    )
    assert rc == 0, err
    ra, rb, rm = np.load(a), np.load(b), np.load(mix)
    for k in ('observations', 'actions', 'qpos', 'qvel', 'terminals', 'hold_actions'):
        np.testing.assert_array_equal(rm[k], np.concatenate([ra[k]] + [rb[k]] * 3))
    ta, tb = len(ra['terminals']) - 2, len(rb['terminals']) - 1
    shares = [src['share_of_transitions'] for src in s['sources']]
    assert shares == pytest.approx([ta / (ta + 3 * tb), 3 * tb / (ta + 3 * tb)])
    meta = json.loads((tmp_path / 'mix.json').read_text())
    assert meta['sources'][1]['repeat'] == 3 and meta['val_path'] is None
    _, train, _ = load_task(ENV, dataset_path=str(mix))
    assert len(train['observations']) == ta + 3 * tb
    rc, _, err = run_cli(
        'merge',
        str(a),
        '--env',
        ENV,
        '--out',
        str(tmp_path / 'm2.npz'),
        '--repeat',
        '1',
        '2',
        capsys=capsys,
    )
    assert rc == 2 and '--repeat has 2 values for 1 inputs' in err
    _train_states_the_mix(mix, a, tmp_path, shares, capsys)


def _train_states_the_mix(mix: Path, plain: Path, tmp_path: Path, shares, capsys) -> None:
    """A run on a merged file states each source's share in ``dataset.json`` and in its
    checkpoints; a run on a file that is not a merge states none."""
    from laser_train.checkpoint import checkpoint_to_resume, read_train_spec
    from laser_train.cli import main as train_cli
    from support.trainer_support import train_args

    assert train_cli(train_args(str(mix), tmp_path / 'run', 2)) == 0
    err = capsys.readouterr().err
    record = json.loads((tmp_path / 'run' / 'dataset.json').read_text())
    assert [s['share_of_transitions'] for s in record['sources']] == pytest.approx(shares)
    assert [s['repeat'] for s in record['sources']] == [1, 3]
    assert f'dataset {mix}: ' in err and 'x3 ' in err
    meta = read_train_spec(checkpoint_to_resume(tmp_path / 'run'))['metadata']
    assert meta['dataset_sources'] == record['sources']
    assert train_cli(train_args(str(plain), tmp_path / 'plain', 2)) == 0
    assert json.loads((tmp_path / 'plain' / 'dataset.json').read_text())['sources'] is None


def _read_bag(bag: Path) -> dict:
    """/sim/step values and /laser/observation messages, read with rosbags (not our reader)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    steps, observations = [], {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        for c, _t, raw in r.messages():
            if c.topic == '/sim/step':
                m = r.deserialize(raw, c.msgtype)
                steps.append({kv.key: kv.value for kv in m.status[0].values})
            elif c.topic == '/laser/observation':
                m = r.deserialize(raw, c.msgtype)
                observations[m.header.frame_id] = np.asarray(m.position, dtype=np.float64)
    return {'steps': steps, 'observations': observations}


# slow: a real rollout recorded and converted; the converter's transition-by-transition tests on
# bags of real MuJoCo steps stay
@pytest.mark.slow
def test_round_trip_of_a_real_rollout_of_the_shipped_policy(tmp_path, capsys):
    """laser-rollout (bridge, policy node, recorder over rclpy, MCAP) -> from-bags -> OGBench's
    loader: each transition is the bridge's (observation before, action applied, next
    observation), the observations the policy node was sent included, and OGBench's
    reward/mask are the bridge's /sim/step reward and success."""
    from laser_train.data.load import load_task
    from sim_bridge.tools.rollout import private_domain_id

    bag = tmp_path / 'bag'
    env = dict(os.environ, LASER_ROS_BACKEND=os.environ.get('LASER_ROS_BACKEND_UNDER_TEST', 'auto'))
    r = subprocess.run(
        [
            sys.executable,
            '-m',
            'sim_bridge.tools.rollout',
            '--checkpoint',
            str(SHIPPED),
            '--episodes',
            '2',
            '--seed',
            '0',
            '--out',
            str(bag),
            '--timeout',
            '240',
            '--domain-id',
            str(private_domain_id(os.getpid() + 29)),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=300,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    out = tmp_path / 'rec.npz'
    rc, s, err = run_cli('from-bags', str(bag), '--out', str(out), capsys=capsys)
    assert rc == 0, err
    assert s['train_episodes'] == 2 and s['episodes_skipped'] == 0 and s['bags_refused'] == 0
    assert s['reward_check']['reward_mismatches'] == 0
    assert s['reward_check']['success_mismatches'] == 0

    rec = _read_bag(bag)
    _, train, _ = load_task(ENV, dataset_path=str(out))
    steps = rec['steps']
    assert len(steps) == len(train['observations']) == s['transitions_train']

    def vec(text: str) -> np.ndarray:
        return np.array([float(x) for x in text.split(',')])

    prev = None
    for i, v in enumerate(steps):
        before = vec(v['prev_observation']) if v['step'] == '1' else prev
        np.testing.assert_array_equal(train['observations'][i], before.astype(np.float32))
        np.testing.assert_array_equal(train['actions'][i], vec(v['action']).astype(np.float32))
        np.testing.assert_array_equal(
            train['next_observations'][i], vec(v['observation']).astype(np.float32)
        )
        if v['chunk_index'] == '0':  # the observation this chunk answered is the one stepped from
            frame = f"{v['episode']}:{int(v['step']) - 1}"
            np.testing.assert_array_equal(rec['observations'][frame], before)
        # OGBench's relabelling of s_k is the env's reward/success of the step that applied a_k
        assert train['rewards'][i] == float(v['reward'])
        assert (train['masks'][i] == 0) == (v['success'] == '1')
        prev = vec(v['observation'])
    assert train['terminals'].sum() == 2
    successes = sum(v['success'] == '1' for v in steps)
    assert s['successful_episodes'] == sum(v['terminated'] == '1' for v in steps) and successes >= 1


# slow: more bag conversions; the transition-by-transition check and the merge stay
@pytest.mark.slow
def test_a_reward_that_ogbench_would_not_give_is_reported(tmp_path, capsys):
    sim_bag(tmp_path / 'bag', episodes=1, bad_reward_at=7)
    rc, s, err = run_cli(
        'from-bags', str(tmp_path / 'bag'), '--out', str(tmp_path / 'r.npz'), capsys=capsys
    )
    assert rc == 0, err
    assert s['reward_check']['reward_mismatches'] == 1
    assert "OGBench's relabelling disagrees with /sim/step on 1 rewards" in err


def rewrite_bag(
    src: Path, dst: Path, *, robots: int = 1, trim: bool = False, policies: tuple[str, ...] = ()
) -> None:
    """A copy of ``src`` (a sim_bag) as a robot's bag would go wrong: its /sim/step also under
    ``/robot<i>/sim/step`` for ``robots`` > 1, its observations one value short (``trim``: a
    bridge of another observation size), or the policy node's /diagnostics naming each of
    ``policies``' weights in turn (a policy changed mid-bag)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    enc, w = Encoder(), BagWriter(dst)
    with AnyReader([src], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        msgs = list(r.messages())
        for c in r.connections:
            w.add_topic(c.topic, c.msgtype)
        steps = [f'/robot{i}/sim/step' for i in range(2, robots + 1)]
        for t in steps + (['/diagnostics'] if policies else []):
            w.add_topic(t, TOPIC_TYPES['/sim/step'])
        for n, p in enumerate(policies):
            vals = {'weights_sha256': p, 'checkpoint': f'policy-{n}'}
            w.write('/diagnostics', enc.diag(n, [(0, 'laser_policy_node', '', vals)]), n + 1)
        for c, t, raw in msgs:
            if c.topic == '/sim/step' and trim:
                st = r.deserialize(raw, c.msgtype).status[0]
                vals = {kv.key: kv.value for kv in st.values}
                for k in ('observation', 'prev_observation'):
                    if k in vals:
                        vals[k] = vals[k].rsplit(',', 1)[0]
                raw = enc.diag(t, [(0, st.name, '', vals)])
            w.write(c.topic, raw, t)
            if c.topic == '/sim/step':
                for s in steps:
                    w.write(s, raw, t)
    w.close()


def test_other_sizes_several_robots_and_a_changed_policy_are_refused(two_bags, tmp_path, capsys):
    root, _, _ = two_bags
    rewrite_bag(root / 'a', tmp_path / 'same', policies=('ab' * 32,))  # one policy: kept
    rewrite_bag(root / 'a', tmp_path / 'trim', trim=True)
    rewrite_bag(root / 'a', tmp_path / 'fleet', robots=2)
    rewrite_bag(root / 'a', tmp_path / 'swap', policies=('ab' * 32, 'cd' * 32))
    bags = [str(tmp_path / n) for n in ('same', 'trim', 'fleet', 'swap')]
    out = tmp_path / 'rec.npz'
    rc, s, err = run_cli('from-bags', *bags, '--out', str(out), capsys=capsys)
    assert rc == 0, err
    refused = [ln for ln in err.splitlines() if 'refused' in ln]
    assert len(refused) == 3 and len(err.strip().splitlines()) == 3, err
    assert 'trim: observation of 27 values' in refused[0] and 'has 28' in refused[0]
    assert 'mixed sources: steps of several robots (/robot2/sim/step)' in refused[1]
    assert 'mixed sources: the policy changed within the bag' in refused[2]
    assert s['bags_refused'] == 3 and s['train_episodes'] == 2
    meta = json.loads((tmp_path / 'rec.json').read_text())
    assert meta['bags'][0]['policy_weights_sha256'] == ['ab' * 32]
    assert [b['refused'] is None for b in meta['bags']] == [True, False, False, False]
    # the trimmed bag first: it is refused against its own env's sizes, not taken as the measure
    rc, s, err = run_cli(
        'from-bags', bags[1], bags[0], '--out', str(tmp_path / 'r2.npz'), capsys=capsys
    )
    assert rc == 0 and s['bags_refused'] == 1 and s['train_episodes'] == 2, err
    # a --val that leaves no training episode: one line, nothing written
    rc, _, err = run_cli(
        'from-bags', bags[0], '--out', str(tmp_path / 'v.npz'), '--val', '0.9', capsys=capsys
    )
    assert rc == 2 and len(err.strip().splitlines()) == 1 and 'leaves no training episode' in err
    assert not (tmp_path / 'v.npz').exists() and not (tmp_path / 'v.json').exists()
