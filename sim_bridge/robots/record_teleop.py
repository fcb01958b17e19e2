"""Record teleoperated Reacher episodes over ROS 2: the recorder, the noisy teleoperator and the
driver as three node processes on a private loopback domain, as docs/own-robot.md spells out.

    python -m sim_bridge.robots.record_teleop --episodes 500 --seed 1000 --out bags/reacher-teleop

Prints the driver's summary (episodes, successes, refused commands) and the bag; exit status 0
when every process ended cleanly.
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    from sim_bridge.robots import ROBOTS
    from sim_bridge.tools.processes import RECORDER_MODULE, Rollout, loopback_env, node_command

    ap = argparse.ArgumentParser(prog='record_teleop', description=__doc__.split('\n\n')[0])
    ap.add_argument('--episodes', type=int, default=500)
    ap.add_argument('--seed', type=int, default=1000, help="the first episode's seed")
    ap.add_argument('--operator-seed', type=int, default=0, help="the teleoperator's own")
    ap.add_argument('--out', required=True, help='bag directory to create')
    ap.add_argument('--timeout', type=float, default=3600.0, metavar='S')
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.seed < 0 or a.operator_seed < 0:
        ap.error('--episodes must be >= 1, the seeds >= 0')
    robot = ROBOTS['reacher']
    run = Rollout(env=loopback_env())
    run.start(
        'recorder', node_command(RECORDER_MODULE, {'bag': a.out, 'topics': list(robot.topics)})
    )
    while run.bag is None and run.children['recorder'].poll() is None:
        run.pump(0.1)
    run.start('teleop', node_command('sim_bridge.robots.reacher_teleop', {'seed': a.operator_seed}))
    driver = {'episodes': a.episodes, 'seed': a.seed, 'wait_for_subscribers': 2}
    run.start('driver', node_command(robot.driver, driver))
    try:
        how = run.wait_for('driver', others=('teleop', 'recorder'), timeout=a.timeout)
        rc = run.children['driver'].poll() if how == 'exited' else 1
        run.pump(1.0)  # the last messages reach the recorder
    finally:
        rcs = run.stop(('teleop', 'recorder'))
        run.kill_all()
    for line in run.children['driver'].stdout_lines:
        if line.startswith('SUMMARY '):
            s = json.loads(line[len('SUMMARY ') :])
            run.say(
                'record_teleop',
                f"{s['episodes']} episodes from seed {a.seed}: {s['successes']} successes "
                f"({s['success_rate']:.3f}), {s['refused_commands']} refused commands; bag {a.out}",
            )
    return 0 if rc == 0 and not any(rcs.values()) else 1


if __name__ == '__main__':
    sys.exit(main())
