"""ROS 2 (Jazzy) launch file for a recorded rollout: the same three processes and parameters as
``laser-rollout`` (policy node, MuJoCo bridge, MCAP recorder); the launch ends when the bridge
has run its episodes.

    ros2 launch laser_rollout.launch.py episodes:=10 seed:=0 \\
        checkpoint:=/path/to/policy env:=cube-single-play-singletask-task2-v0 bag:=bags/run1

How the nodes are started, and why not with ``launch_ros.actions.Node``: ``laser_policy_node``,
``sim_bridge_node`` and ``mcap_recorder`` are console scripts of this pip package (see
pyproject.toml), installed into the ``bin/`` of the Python environment that ROS uses (e.g.
``pip install -e .`` in a venv made with ``--system-site-packages`` after sourcing
``/opt/ros/jazzy/setup.bash``). ``launch_ros.actions.Node(package=..., executable=...)`` finds
executables through the ament index, in ``<prefix>/lib/<package>/``, which a pip install does
not create -- so it would not find them. ``ExecuteProcess`` starts them by name from ``PATH``,
and ``--ros-args -p name:=value`` passes the parameters exactly as ``Node(parameters=...)``
would. With rclpy importable the nodes pick laser_ros.comm's rclpy backend themselves
(``LASER_ROS_BACKEND=auto``), so they are ordinary ROS 2 nodes (``ros2 node list``,
``ros2 param``, remapping).

Built as a ROS 2 package instead (``colcon build --packages-select laser_ros``, package.xml),
this file is installed to ``<prefix>/share/laser_ros/launch/`` (``ros2 launch laser_ros
laser_rollout.launch.py ...``), the shipped policy is found in the installed Python package,
and the executables to ``<prefix>/lib/laser_ros/`` (setup.cfg), where ``ros2 run`` looks but
``PATH`` does not: there, that directory is put first on the nodes' ``PATH``.
"""

import importlib.util
import os
from datetime import datetime

from launch import LaunchDescription
from launch.actions import (
    DeclareLaunchArgument,
    EmitEvent,
    ExecuteProcess,
    LogInfo,
    RegisterEventHandler,
)
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration


def _shipped_policy(name='cube-single-play-task2'):
    """laser_ros/policies/<name>: beside this file in the source tree, else in the installed
    laser_ros Python package (colcon or pip install; located without importing it)."""
    here = os.path.normpath(
        os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'policies', name)
    )
    spec = None if os.path.isdir(here) else importlib.util.find_spec('laser_ros')
    if spec is None or not spec.submodule_search_locations:
        return here
    return os.path.join(list(spec.submodule_search_locations)[0], 'policies', name)


SHIPPED_POLICY = _shipped_policy()
# colcon install: <prefix>/share/laser_ros/launch/ -> <prefix>/lib/laser_ros/ (the executables)
COLCON_LIB = os.path.normpath(
    os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', '..', '..', 'lib', 'laser_ros')
)
NODE_ENV = (
    {'PATH': COLCON_LIB + os.pathsep + os.environ.get('PATH', '')}
    if os.path.isfile(os.path.join(COLCON_LIB, 'laser_policy_node'))
    else None
)


def _params(**params):
    """['-p', ['name:=', value], ...] (a list element of a cmd is a concatenated substitution)."""
    out = []
    for name, value in params.items():
        out += ['-p', [f'{name}:=', value]]
    return out


def _launch_arguments():
    """The launch arguments: the rollout's settings, each with its default and description."""
    return [
        DeclareLaunchArgument(
            'checkpoint',
            default_value=SHIPPED_POLICY,
            description='policy directory (policy.json + policy.safetensors)',
        ),
        DeclareLaunchArgument(
            'env',
            default_value='cube-single-play-singletask-task2-v0',
            description='OGBench single-task environment',
        ),
        DeclareLaunchArgument('episodes', default_value='10', description='episodes to run'),
        DeclareLaunchArgument(
            'seed', default_value='0', description='episode i resets with seed+i; policy noise seed'
        ),
        DeclareLaunchArgument(
            'deterministic', default_value='false', description='policy without sampling noise'
        ),
        DeclareLaunchArgument('device', default_value='cpu', description='torch device'),
        DeclareLaunchArgument(
            'control_period_s',
            default_value='0.0',
            description='0: lockstep; > 0: realtime, one action per period',
        ),
        DeclareLaunchArgument(
            'action_timeout_s',
            default_value='10.0',
            description='hold and re-ask after this long without a valid chunk',
        ),
        DeclareLaunchArgument(
            'camera',
            default_value='false',
            description='also record rendered camera frames (laser-analyze --video)',
        ),
        DeclareLaunchArgument(
            'bag',
            default_value=f'bags/rollout_{datetime.now():%Y_%m_%d-%H_%M_%S}',
            description='bag directory to create',
        ),
    ]


def _node_processes():
    """The recorder, the policy node and the bridge, each started by name with its parameters."""
    arg = LaunchConfiguration
    recorder = ExecuteProcess(
        name='mcap_recorder',
        output='screen',
        sigterm_timeout='15',
        additional_env=NODE_ENV,
        cmd=['mcap_recorder', '--ros-args', *_params(bag=arg('bag'))],
    )
    policy = ExecuteProcess(
        name='laser_policy_node',
        output='screen',
        additional_env=NODE_ENV,
        cmd=[
            'laser_policy_node',
            '--ros-args',
            *_params(
                checkpoint=arg('checkpoint'),
                seed=arg('seed'),
                deterministic=arg('deterministic'),
                device=arg('device'),
            ),
        ],
    )
    bridge = ExecuteProcess(
        name='sim_bridge_node',
        output='screen',
        additional_env=NODE_ENV,
        cmd=[
            'sim_bridge_node',
            '--ros-args',
            *_params(
                env=arg('env'),
                episodes=arg('episodes'),
                seed=arg('seed'),
                control_period_s=arg('control_period_s'),
                action_timeout_s=arg('action_timeout_s'),
                camera=arg('camera'),
                wait_for_subscribers='2',
                wait_for_recorder='true',
                policy_check='true',
            ),
        ],
    )
    return recorder, policy, bridge


def generate_launch_description():
    arg = LaunchConfiguration
    args = _launch_arguments()
    recorder, policy, bridge = _node_processes()
    # the bridge exits after its episodes: then stop the others (SIGINT; the recorder finalises)
    done = RegisterEventHandler(
        OnProcessExit(
            target_action=bridge,
            on_exit=[
                LogInfo(msg=['rollout finished; bag: ', arg('bag')]),
                EmitEvent(event=Shutdown(reason='the bridge finished its episodes')),
            ],
        )
    )
    return LaunchDescription([*args, recorder, policy, bridge, done])
