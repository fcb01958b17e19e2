"""laser-rollout --robot NAME: a policy trained on a robot's recordings, run on that robot (ROS 2).

    laser-rollout --robot reacher --checkpoint laser_ros/policies/reacher-teleop \\
        --episodes 50 --seed 7000 --out bags/reacher-eval

The same launch as for the simulated tasks, with the robot's own driver in the bridge's place:
``mcap_recorder`` (the robot's topics, the policy's observations and chunks, ``/diagnostics``),
``laser_policy_node`` with the policy, ``laser_robot_adapter`` (the robot's messages -> the
policy's observations by the mapping recorded in the policy file, chunks -> commands), then the
robot's driver (``sim_bridge.robots.ROBOTS``) for ``--episodes`` episodes from seed ``--seed``.
When the driver exits, the others are stopped (the recorder last) and the driver's own success
count is printed: ``success rate X (K/N)``. Private ROS domain, loopback only, as every run.
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path
from typing import Any

from laser_ros import topics
from sim_bridge.robots import ROBOTS
from sim_bridge.tools.processes import (
    ADAPTER_MODULE,
    POLICY_MODULE,
    RECORDER_MODULE,
    Rollout,
    loopback_env,
    node_command,
    supervise,
)

RECORDED_RUN_TOPICS = (
    f'{topics.OBSERVATION}:{topics.TOPIC_TYPES[topics.OBSERVATION]}',
    f'{topics.ACTION_CHUNK}:{topics.TOPIC_TYPES[topics.ACTION_CHUNK]}',
    f'{topics.DIAGNOSTICS}:{topics.TOPIC_TYPES[topics.DIAGNOSTICS]}',
)


def plan(a: argparse.Namespace, ckpt: str, bag: Path) -> dict[str, list[str]]:
    """The run's processes in start order (the driver last: it starts the first episode once the
    adapter and the recorder read its state)."""
    robot = ROBOTS[a.robot]
    return {
        'recorder': node_command(
            RECORDER_MODULE,
            {'bag': str(bag), 'topics': list(robot.topics) + list(RECORDED_RUN_TOPICS)},
        ),
        'policy': node_command(
            POLICY_MODULE,
            {
                'checkpoint': ckpt,
                'seed': a.seed,
                'deterministic': a.deterministic,
                'device': a.device,
            },
        ),
        'adapter': node_command(ADAPTER_MODULE, {'policy': ckpt}),
        'driver': node_command(
            robot.driver, {'episodes': a.episodes, 'seed': a.seed, 'wait_for_subscribers': 2}
        ),
    }


def driver_summary(run: Rollout) -> dict[str, Any] | None:
    import json

    child = run.children.get('driver')
    for line in reversed(child.stdout_lines if child else []):
        if line.startswith('SUMMARY '):
            return json.loads(line[len('SUMMARY ') :])
    return None


def run_on_robot(a: argparse.Namespace, ckpt: str, spec: dict[str, Any], bag: Path) -> int:
    """The run (module doc); its exit status (0, 1 a process failed, 130 interrupted)."""
    import signal

    env = loopback_env(a.domain_id)
    run = Rollout(env=env, verbose=a.verbose)
    run.say(
        'rollout',
        f'{Path(ckpt)} on the {a.robot} robot ({ROBOTS[a.robot].description}): {a.episodes} '
        f'episodes, seed {a.seed}; ROS_DOMAIN_ID {env["ROS_DOMAIN_ID"]}, loopback only',
    )
    stop_flag = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop_flag.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    cmds = plan(a, ckpt, bag)
    rc = 0
    try:
        run.start('recorder', cmds['recorder'])
        while run.bag is None and run.children['recorder'].poll() is None:
            run.pump(0.1)  # the recorder is subscribed before anything it must record is sent
        others = ('policy', 'adapter', 'recorder')
        rc = supervise(run, cmds, others, ('driver', *others), a, stop_flag, lead='driver')
    finally:
        run.kill_all()
        for s, h in old.items():
            signal.signal(s, h)
    s = driver_summary(run)
    if run.bag:
        n = f' ({run.bag_messages} messages)' if run.bag_messages is not None else ''
        run.say('rollout', f'bag: {run.bag}{n}')
    if s:
        run.say(
            'rollout',
            f"{a.robot}: {s['episodes']} episodes, seed {a.seed}: success rate "
            f"{s['success_rate']:.3f} ({s['successes']}/{s['episodes']}), "
            f"{s['refused_commands']} refused commands",
        )
    elif rc == 0:
        run.say('rollout', 'FAILED: the driver printed no SUMMARY')
        rc = 1
    return rc
