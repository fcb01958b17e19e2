"""The fallback DDS backend's message layer, ``laser_ros.msgs`` (classes with defaults on rosbags'
typestore), against rosbags' typestore used directly (not a test). Prints one JSON document.

Per message of the hot path (an observation ``sensor_msgs/JointState``, an action chunk
``trajectory_msgs/JointTrajectory``, a ``/sim/step`` ``diagnostic_msgs/DiagnosticArray``): build
+ serialize and deserialize, microseconds per call, for ``laser_ros.msgs`` (``get_class``,
``serialize``, ``deserialize``: what the DDS backend calls) and raw rosbags (``types[...]`` given
every field, ``serialize_cdr``, ``deserialize_cdr``). Both produce the same CDR bytes (checked
first). The difference is the layer's cost: defaults, converting numeric arrays when a field is
set, one-line errors. The two run interleaved, round by round, and each ratio is taken within a
round: the machine may be loaded, so read the ratios (median over rounds), not the absolute times.

    .venv/bin/python benchmarks/bench_msg_codec.py [--rounds 7] [--n 2000]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), '..')))

import numpy as np
from rosbags.typesys import Stores, get_typestore

from laser_ros import msgs

OBS_DIM, HORIZON, ACTION_DIM, STEP_VALUES = 28, 5, 5, 12


def ours() -> dict[str, tuple]:
    """name -> (make(), serialize(msg), deserialize(bytes)) for laser_ros.msgs."""
    C = msgs.get_class
    Time, Header = C('builtin_interfaces/msg/Time'), C('std_msgs/msg/Header')
    Duration = C('builtin_interfaces/msg/Duration')
    JS, JT = C('sensor_msgs/msg/JointState'), C('trajectory_msgs/msg/JointTrajectory')
    Pt = C('trajectory_msgs/msg/JointTrajectoryPoint')
    DA, DS = C('diagnostic_msgs/msg/DiagnosticArray'), C('diagnostic_msgs/msg/DiagnosticStatus')
    KV = C('diagnostic_msgs/msg/KeyValue')
    obs, chunk = np.linspace(-1, 1, OBS_DIM), np.linspace(-1, 1, HORIZON * ACTION_DIM)

    def header():
        return Header(stamp=Time(sec=12, nanosec=345), frame_id='')

    makers = {
        'sensor_msgs/msg/JointState': lambda: JS(header=header(), position=obs.tolist()),
        'trajectory_msgs/msg/JointTrajectory': lambda: JT(
            header=header(),
            joint_names=[f'a{i}' for i in range(ACTION_DIM)],
            points=[
                Pt(
                    positions=chunk[j * ACTION_DIM : (j + 1) * ACTION_DIM].tolist(),
                    time_from_start=Duration(sec=0, nanosec=50_000_000 * j),
                )
                for j in range(HORIZON)
            ],
        ),
        'diagnostic_msgs/msg/DiagnosticArray': lambda: DA(
            header=header(),
            status=[
                DS(
                    level=b'\x00',
                    name='step',
                    message='',
                    hardware_id='sim',
                    values=[KV(key=f'k{i}', value=repr(0.1 * i)) for i in range(STEP_VALUES)],
                )
            ],
        ),
    }
    return {
        n: (make, lambda m, n=n: msgs.serialize(m, n), lambda b, n=n: msgs.deserialize(b, n))
        for n, make in makers.items()
    }


def rosbags_codec() -> dict[str, tuple]:
    """The same messages with rosbags' own typestore (ROS 2 Jazzy) and classes."""
    ts = get_typestore(Stores.ROS2_JAZZY)
    T = ts.types
    Time, Header = T['builtin_interfaces/msg/Time'], T['std_msgs/msg/Header']
    Duration = T['builtin_interfaces/msg/Duration']
    JS, JT = T['sensor_msgs/msg/JointState'], T['trajectory_msgs/msg/JointTrajectory']
    Pt = T['trajectory_msgs/msg/JointTrajectoryPoint']
    DA, DS = T['diagnostic_msgs/msg/DiagnosticArray'], T['diagnostic_msgs/msg/DiagnosticStatus']
    KV = T['diagnostic_msgs/msg/KeyValue']
    obs, chunk = np.linspace(-1, 1, OBS_DIM), np.linspace(-1, 1, HORIZON * ACTION_DIM)
    empty = np.zeros(0, dtype=np.float64)

    def header():
        return Header(stamp=Time(sec=12, nanosec=345), frame_id='')

    makers = {
        'sensor_msgs/msg/JointState': lambda: JS(
            header=header(),
            name=[],
            position=np.asarray(obs.tolist()),
            velocity=empty,
            effort=empty,
        ),
        'trajectory_msgs/msg/JointTrajectory': lambda: JT(
            header=header(),
            joint_names=[f'a{i}' for i in range(ACTION_DIM)],
            points=[
                Pt(
                    positions=np.asarray(chunk[j * ACTION_DIM : (j + 1) * ACTION_DIM].tolist()),
                    velocities=empty,
                    accelerations=empty,
                    effort=empty,
                    time_from_start=Duration(sec=0, nanosec=50_000_000 * j),
                )
                for j in range(HORIZON)
            ],
        ),
        'diagnostic_msgs/msg/DiagnosticArray': lambda: DA(
            header=header(),
            status=[
                DS(
                    level=0,
                    name='step',
                    message='',
                    hardware_id='sim',
                    values=[KV(key=f'k{i}', value=repr(0.1 * i)) for i in range(STEP_VALUES)],
                )
            ],
        ),
    }
    return {
        n: (
            make,
            lambda m, n=n: bytes(ts.serialize_cdr(m, n)),
            lambda b, n=n: ts.deserialize_cdr(b, n),
        )
        for n, make in makers.items()
    }


def per_call_us(fn, arg, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn(arg)
    return (time.perf_counter() - t0) / n * 1e6


def measure(codec: tuple, n: int) -> dict[str, float]:
    make, ser, de = codec
    data = ser(make())
    return {
        'build_serialize_us': per_call_us(lambda _: ser(make()), None, n),
        'deserialize_us': per_call_us(de, data, n),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rounds', type=int, default=7)
    ap.add_argument('--n', type=int, default=2000, help='calls per measurement')
    a = ap.parse_args()
    a_codecs, b_codecs = ours(), rosbags_codec()
    for name in a_codecs:  # same bytes on the wire, else the comparison means nothing
        ma, mb = a_codecs[name], b_codecs[name]
        if ma[1](ma[0]()) != mb[1](mb[0]()):
            raise SystemExit(f'error: {name}: the two codecs write different CDR bytes')
    rows: dict[str, list[dict[str, float]]] = {name: [] for name in a_codecs}
    for r in range(a.rounds):
        for name in a_codecs:
            pair = [('laser_ros.msgs', a_codecs[name]), ('rosbags', b_codecs[name])]
            if r % 2:
                pair.reverse()  # neither codec always runs first
            got = {label: measure(codec, a.n) for label, codec in pair}
            rows[name].append(
                {
                    **{f'{k}_{label}': v for label, d in got.items() for k, v in d.items()},
                    **{
                        f'{k}_ours_over_rosbags': got['laser_ros.msgs'][k] / got['rosbags'][k]
                        for k in got['rosbags']
                    },
                }
            )
    out = {
        'benchmark': 'bench_msg_codec',
        'rounds': a.rounds,
        'calls_per_measurement': a.n,
        'load_avg_1m': round(os.getloadavg()[0], 2),
        'messages': {},
    }
    for name, rs in rows.items():
        out['messages'][name] = {k: round(float(np.median([x[k] for x in rs])), 3) for k in rs[0]}
    print(json.dumps(out, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
