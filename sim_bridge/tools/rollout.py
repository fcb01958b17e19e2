"""laser-rollout: one command for a recorded rollout (policy node + bridge + recorder).

    laser-rollout --episodes 10                       # the shipped policy on its task
    laser-rollout --checkpoint runs/laser --env cube-single-play-singletask-task2-v0 \\
        --episodes 50 --seed 0 --out bags/laser-task2 --analyze
    laser-rollout --robot reacher --checkpoint laser_ros/policies/reacher-teleop --episodes 50

Like a launch file, it starts ``mcap_recorder``, ``laser_policy_node`` and ``sim_bridge_node`` as
three separate processes (each with its own ``--ros-args``), on a private ``ROS_DOMAIN_ID`` and
a loopback-only DDS configuration (:func:`loopback_env`: nothing leaves the machine), waits for
the bridge to finish K episodes, stops the policy node and the recorder with SIGINT (the
recorder finalises the bag), checks every exit status and prints where the bag is and the
bridge's own summary (``--analyze``: also ``laser-analyze`` on the bag). Output is one ordered
line per event (``[rollout]``, ``[recorder]``, ``[policy]``, ``[bridge]``); ``-v`` also forwards
the nodes' INFO lines. When a process fails, the others are stopped (bridge, policy node, then
recorder, so the bag is still finalised) and the failed one's last stderr lines are printed.

``--robot NAME`` runs a policy trained on a robot's recordings on that robot: its driver
(``sim_bridge.robots.ROBOTS``) in the bridge's place and ``laser_robot_adapter`` between it and
the policy node (sim_bridge/tools/robot_rollout.py); it prints the driver's ``success rate X
(K/N)``.

``--camera`` also records rendered frames of the scene (``sensor_msgs/CompressedImage`` on
``/sim/camera/image/compressed``; ``laser-analyze BAG --video DIR`` turns them into one MP4 per
episode); off by default, since software rendering costs far more than the simulation.

``--foxglove [PORT]`` also starts ``laser_live_view`` (sim_bridge/tools/live_view_node.py; needs
``pip install 'laser-ros[foxglove]'``): a live view of the run's topics in Foxglove over the
Foxglove WebSocket protocol on ws://127.0.0.1:PORT (default 8765; 0: any free port; loopback
only, like the rest of the run). The bridge waits for its subscriptions as for the recorder's
(one reader never stands in for the other). A Foxglove client gets what is published after it
subscribed, and a lockstep run can be over within seconds: to watch, ``--control-period 0.05``
runs it in real time.

Exit status: 0; 1 a process failed or the run timed out; 2 bad arguments or no policy;
130 interrupted (Ctrl-C: the run is stopped cleanly, the bag kept).

Determinism: in lockstep mode (the default) with ``--seed S`` the observations and actions are
exactly those of ``laser_train.evaluate.evaluate(env, policy, K, seed=S)``.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from laser_ros.policy_node import DEFAULT_CHECKPOINT
from sim_bridge.tools.processes import (  # noqa: F401  (the run's machinery, re-exported)
    BRIDGE_MODULE,
    LIVE_VIEW_MODULE,
    POLICY_MODULE,
    RECORDER_MODULE,
    Child,
    Rollout,
    loopback_env,
    node_command,
    private_domain_id,
    ros_value,
    supervise,
)

FOXGLOVE_PORT = 8765
DEFAULT_ENV = 'cube-single-play-singletask-task2-v0'
TRAIN_HINT = (
    'laser-train train --agent laser --env cube-single-play-singletask-task2-v0 '
    '--dataset data/cube-single-play-v0.npz --out runs/laser, then pass '
    '--checkpoint runs/laser'
)


def robot_remaps(namespace: str) -> list[str]:
    """``--ros-args`` that put a node of one robot of a fleet (``laser_policy_node -p robots:=N``)
    under ``namespace``: the node itself (``__ns``) and every per-robot topic of docs/topics.md
    (observation, action chunk, steps, effector, episodes, clock, camera), by remapping; only
    ``/diagnostics`` stays shared. N bridges started with these run side by side."""
    from laser_ros import topics

    ns = '/' + namespace.strip('/')
    args = ['-r', f'__ns:={ns}']
    for t in (
        topics.OBSERVATION,
        topics.ACTION_CHUNK,
        topics.STEP,
        topics.EFFECTOR,
        topics.EPISODE,
        topics.CLOCK,
        topics.CAMERA,
    ):
        args += ['-r', f'{t}:={ns}{t}']
    return args


def policy_params(
    checkpoint: str,
    *,
    seed: int = 0,
    deterministic: bool = False,
    device: str = 'cpu',
    **extra: Any,
) -> dict[str, Any]:
    return {
        'checkpoint': checkpoint,
        'seed': seed,
        'deterministic': deterministic,
        'device': device,
        **extra,
    }


def bridge_params(
    env: str,
    episodes: int,
    *,
    seed: int = 0,
    control_period_s: float = 0.0,
    action_timeout_s: float = 10.0,
    recorder: bool = True,
    max_consecutive_timeouts: int = 10,
    wait_timeout_s: float = 120.0,
    viewers: int = 0,
    **extra: Any,
) -> dict[str, Any]:
    """``viewers``: readers of every topic besides the policy node and the recorder (1 with
    ``--foxglove``): the bridge waits for them too, so one cannot stand in for the recorder."""
    p = {
        'env': env,
        'episodes': episodes,
        'seed': seed,
        'control_period_s': float(control_period_s),
        'action_timeout_s': float(action_timeout_s),
        'max_consecutive_timeouts': max_consecutive_timeouts,
        'wait_for_subscribers': (2 if recorder else 1) + viewers,
        'wait_for_recorder': recorder,
        'policy_check': True,
        'wait_timeout_s': float(wait_timeout_s),
    }
    if viewers:
        p['extra_readers'] = viewers
    return {**p, **extra}


def read_policy_spec(checkpoint: str | Path) -> dict[str, Any] | None:
    """The policy.json spec of a checkpoint (anything load_policy accepts), or None."""
    from laser_train.policy import POLICY_SPEC, resolve_policy_dir

    try:
        return json.loads((resolve_policy_dir(checkpoint) / POLICY_SPEC).read_text()).get('spec')
    except (OSError, ValueError, AttributeError):
        return None


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = _parser()
    a = ap.parse_args(argv)
    check_numbers(ap, a)
    _check_optional_features(ap, a)
    return a


def _parser() -> argparse.ArgumentParser:
    """``laser-rollout``'s command line: the rollout's settings, then camera, live view and the
    end-of-run analysis."""
    ap = argparse.ArgumentParser(
        prog='laser-rollout',
        description=__doc__.split('\n\n')[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        '--checkpoint',
        default=None,
        help=f'policy directory (default: the shipped policy, {DEFAULT_CHECKPOINT})',
    )
    ap.add_argument('--env', default=None, help="OGBench single-task env (default: the policy's)")
    ap.add_argument(
        '--robot',
        default=None,
        choices=sorted(_robots()),
        help="instead of a simulated task: this robot's driver, a policy trained on its "
        'recordings (sim_bridge/tools/robot_rollout.py)',
    )
    ap.add_argument('--episodes', type=int, default=10, help='episodes to run (default 10)')
    ap.add_argument(
        '--out', default=None, help='bag directory to create (default: bags/rollout_<date-time>)'
    )
    ap.add_argument(
        '--seed',
        type=int,
        default=0,
        help='episode i resets with seed+i; the policy noise generator is seeded with it',
    )
    ap.add_argument('--deterministic', action='store_true', help='policy without sampling noise')
    ap.add_argument(
        '--control-period',
        type=float,
        default=0.0,
        metavar='S',
        help='0: lockstep (default); > 0: realtime, one action every S seconds',
    )
    ap.add_argument(
        '--action-timeout',
        type=float,
        default=10.0,
        metavar='S',
        help='hold and re-ask when no valid chunk arrives within S seconds (default 10)',
    )
    ap.add_argument(
        '--max-timeouts',
        type=int,
        default=10,
        help='give up after this many consecutive timeouts (0: never; default 10)',
    )
    ap.add_argument('--device', default='cpu', help='torch device of the policy node')
    ap.add_argument(
        '--domain-id', type=int, default=None, help='ROS_DOMAIN_ID (default: private, from the pid)'
    )
    ap.add_argument(
        '--timeout',
        type=float,
        default=0.0,
        metavar='S',
        help='stop everything after S seconds (0: no limit)',
    )
    _add_recording_arguments(ap)
    return ap


def _robots() -> dict[str, Any]:
    from sim_bridge.robots import ROBOTS

    return ROBOTS


def _add_recording_arguments(ap: argparse.ArgumentParser) -> None:
    """The camera, Foxglove live view, analysis and verbosity options of ``ap``."""
    ap.add_argument(
        '--camera',
        action='store_true',
        help='record rendered camera frames too (/sim/camera/image/compressed; '
        'laser-analyze BAG --video DIR makes MP4s of them); slower',
    )
    ap.add_argument(
        '--camera-width', type=int, default=160, metavar='PX', help='frame width (default 160)'
    )
    ap.add_argument(
        '--camera-height', type=int, default=120, metavar='PX', help='frame height (default 120)'
    )
    ap.add_argument(
        '--camera-fps',
        type=float,
        default=10.0,
        metavar='FPS',
        help='frames per second of sim time (default 10)',
    )
    ap.add_argument(
        '--foxglove',
        nargs='?',
        type=int,
        const=FOXGLOVE_PORT,
        default=None,
        metavar='PORT',
        help='also serve the live topics to Foxglove on ws://127.0.0.1:PORT (default '
        f'{FOXGLOVE_PORT}; 0: any free port); needs foxglove-sdk',
    )
    ap.add_argument(
        '--analyze', action='store_true', help='run laser-analyze on the bag at the end'
    )
    ap.add_argument(
        '-v', '--verbose', action='store_true', help="also forward the nodes' INFO lines"
    )


def _check_optional_features(ap: argparse.ArgumentParser, a: argparse.Namespace) -> None:
    """Refuse (argparse error) a Foxglove port out of range or without foxglove-sdk, and camera
    settings the bridge's camera would refuse."""
    if a.foxglove is not None:
        if not 0 <= a.foxglove <= 65535:
            ap.error(f'--foxglove: {a.foxglove} is not a TCP port (0..65535)')
        import importlib.util

        if importlib.util.find_spec('foxglove') is None:
            ap.error("--foxglove needs the foxglove-sdk package: pip install 'laser-ros[foxglove]'")
    if a.camera:
        from sim_bridge.bridge.camera import CameraConfig

        try:
            CameraConfig(width=a.camera_width, height=a.camera_height, fps=a.camera_fps)
        except ValueError as e:
            ap.error(str(e))


def check_numbers(ap: argparse.ArgumentParser, a: argparse.Namespace) -> None:
    """Refuse (argparse error, exit 2, before any process starts) what the bridge would refuse
    or what could never end: a negative seed, NaN or negative times, a zero action timeout."""
    import math

    if a.episodes < 1:
        ap.error('--episodes must be >= 1')
    if a.seed < 0:
        ap.error(f'--seed must be >= 0 (episode i resets with seed + i), got {a.seed}')
    if a.max_timeouts < 0:
        ap.error(f'--max-timeouts must be >= 0 (0: never give up), got {a.max_timeouts}')
    for flag, v, lo in (
        ('--timeout', a.timeout, 0.0),
        ('--control-period', a.control_period, 0.0),
        ('--action-timeout', a.action_timeout, 0.001),
        ('--camera-fps', a.camera_fps, 0.001),
    ):
        if not math.isfinite(v) or v < lo:
            ap.error(f'{flag} must be a finite number >= {lo:g}, got {v!r}')


def camera_params(a: argparse.Namespace) -> dict[str, Any]:
    """The bridge's camera parameters for ``--camera`` (none without it: the bridge's default
    is off)."""
    if not a.camera:
        return {}
    return {
        'camera': True,
        'camera_width': a.camera_width,
        'camera_height': a.camera_height,
        'camera_fps': float(a.camera_fps),
    }


def plan(
    a: argparse.Namespace, ckpt: str | Path, env_name: str, bag: str | Path
) -> dict[str, list[str]]:
    """The node processes of a run, in start order: name -> command (``foxglove`` only with
    ``--foxglove``)."""
    cmds = {'recorder': node_command(RECORDER_MODULE, {'bag': str(bag)})}
    if a.foxglove is not None:
        cmds['foxglove'] = node_command(LIVE_VIEW_MODULE, {'host': '127.0.0.1', 'port': a.foxglove})
    cmds['policy'] = node_command(
        POLICY_MODULE,
        policy_params(str(ckpt), seed=a.seed, deterministic=a.deterministic, device=a.device),
    )
    cmds['bridge'] = node_command(
        BRIDGE_MODULE,
        bridge_params(
            env_name,
            a.episodes,
            seed=a.seed,
            control_period_s=a.control_period,
            action_timeout_s=a.action_timeout,
            max_consecutive_timeouts=a.max_timeouts,
            viewers=1 if a.foxglove is not None else 0,
            **camera_params(a),
        ),
    )
    return cmds


def _say_summary(run: Rollout) -> None:
    """The bag and the bridge's SUMMARY, one line each."""
    s = run.summary
    if run.bag:
        n = f' ({run.bag_messages} messages)' if run.bag_messages is not None else ''
        run.say('rollout', f'bag: {run.bag}{n}')
    if s and s['episodes']:
        run.say(
            'rollout',
            f"{s['env']}: {s['episodes']} episodes, seed {s['seed']}: success rate "
            f"{s['success_rate']:.3f} ({s['successes']}/{s['episodes']}), mean return "
            f"{s['return_mean']:.2f}, mean length {s['length_mean']:.1f}; {s['steps']} "
            f"steps in {s['run_s']:.2f} s ({(s['steps_per_s'] or 0):.0f} steps/s), "
            f"{s['timeouts']} timeouts, {s['rejected_chunks']} rejected chunks, "
            f"{s['stale_chunks']} stale chunks"
            + (f", {s['camera_frames']} camera frames" if 'camera_frames' in s else ''),
        )


def _robot_main(a: argparse.Namespace, ckpt: str, spec: dict[str, Any]) -> int:
    """``--robot``: the robot's driver in the bridge's place (sim_bridge/tools/robot_rollout.py)."""
    from sim_bridge.tools.robot_rollout import run_on_robot

    if a.env or spec.get('env'):
        print(
            f'laser-rollout: error: --robot {a.robot} runs a policy trained on that robot\'s '
            f'recordings; {ckpt} is one of {a.env or spec.get("env")}',
            file=sys.stderr,
        )
        return 2
    bag = _new_bag_dir(a)
    if bag is None:
        return 2
    return run_on_robot(a, ckpt, spec, bag)


def _new_bag_dir(a: argparse.Namespace) -> Path | None:
    """The bag directory a run creates (``--out``, else bags/rollout_<date-time>), or None after
    one error line when it already holds a bag (a run never writes over a recording)."""
    from sim_bridge.bag.recorder_node import default_bag_dir

    bag = Path(a.out) if a.out else default_bag_dir('bags')
    if bag.exists() and any(bag.glob('*.mcap')):
        print(
            f'laser-rollout: error: {bag} already holds a bag; choose another --out',
            file=sys.stderr,
        )
        return None
    return bag


def _policy_spec(a: argparse.Namespace, ckpt: str | Path) -> dict[str, Any] | None:
    """The policy's spec, or None after one error line (no shipped policy, not a policy)."""
    spec = read_policy_spec(ckpt)
    if spec is None and a.checkpoint is None:
        print(
            f'laser-rollout: error: no policy at {DEFAULT_CHECKPOINT} (none shipped in this '
            f'checkout); train one: {TRAIN_HINT}',
            file=sys.stderr,
        )
    elif spec is None:
        print(
            f'laser-rollout: error: {ckpt}: not a policy checkpoint (no readable policy.json)',
            file=sys.stderr,
        )
    return spec


def main(argv: list[str] | None = None) -> int:
    a = _parse(argv)
    ckpt = a.checkpoint or DEFAULT_CHECKPOINT
    spec = _policy_spec(a, ckpt)
    if spec is None:
        return 2
    if a.robot:
        return _robot_main(a, str(ckpt), spec)
    if not a.env and not spec.get('env'):  # a robot's recordings: no simulated task to run
        print(
            f'laser-rollout: error: {ckpt} was trained with no simulator (a robot\'s recordings, '
            'env empty): serve it on the robot with laser_policy_node (docs/own-robot.md), or '
            'name an OGBench env of its sizes with --env',
            file=sys.stderr,
        )
        return 2
    env_name = a.env or spec.get('env') or DEFAULT_ENV
    from laser_train.policy import env_mismatch

    mismatch = env_mismatch(spec.get('env', ''), env_name)
    if mismatch:  # the bridge refuses other sizes; the same sizes run, but on another task
        print(f'laser-rollout: warning: {mismatch}', file=sys.stderr)

    bag = _new_bag_dir(a)
    if bag is None:
        return 2
    env = loopback_env(a.domain_id)
    run = Rollout(env=env, verbose=a.verbose)
    cam = (
        f'camera {a.camera_width}x{a.camera_height} at {a.camera_fps:g} fps (sim time); '
        if a.camera
        else ''
    )
    run.say(
        'rollout',
        f'{Path(ckpt)} on {env_name}: {a.episodes} episodes, seed {a.seed}, '
        f'{"lockstep" if a.control_period <= 0 else f"realtime {a.control_period:g} s"}; '
        f'{cam}ROS_DOMAIN_ID {env["ROS_DOMAIN_ID"]}, loopback only',
    )
    stop_flag = threading.Event()

    def on_sigint(signum: int, frame: Any) -> None:
        stop_flag.set()

    old = {s: signal.signal(s, on_sigint) for s in (signal.SIGINT, signal.SIGTERM)}
    cmds = plan(a, ckpt, env_name, bag)
    others = tuple(n for n in ('policy', 'foxglove', 'recorder') if n in cmds)
    order = ('bridge',) + others  # stop order: the recorder last
    rc = 0
    try:
        rc = supervise(run, cmds, others, order, a, stop_flag)
    finally:
        run.kill_all()
        for s, h in old.items():
            signal.signal(s, h)
    _say_summary(run)
    if a.analyze and run.bag and rc == 0:
        from sim_bridge.analysis.cli import main as analyze

        run.say('rollout', f'laser-analyze {run.bag}')
        sys.stdout.flush()
        arc = analyze([run.bag])
        rc = rc or (1 if arc else 0)
    return rc


if __name__ == '__main__':
    sys.exit(main())
