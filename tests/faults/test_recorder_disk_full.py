"""The recorder on a disk that fills up, on a real small file system: a 2 MiB tmpfs
(mounted here when the tests run as root; skipped with the reason elsewhere) and a file-size
limit (RLIMIT_FSIZE: write(2) fails with EFBIG, a real kernel failure, no mount needed).

Found by trying it: the recorder logged one error a second while every write failed, then died
in close() with a traceback (exit 1), leaving a footer-less MCAP ending in a half-written chunk
that rosbags refuses. Now (sim_bridge/bag/, "Disk full"): the writer reserves the blocks of the
open chunk and of a close ahead (fallocate KEEP_SIZE), so a full disk closes the bag complete and
indexed with every message before the one that did not fit; where a write fails anyway (the
file-size limit) the file is cut back to its last complete chunk, which `laser-bag recover`
rewrites. Either way: one ``error:`` line, exit status 1, no hang."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from support.nodes import REPO, Harness, time_msg
from support.bags import read_bag

from laser_ros.comm import QoSProfile, msg_type
from sim_bridge.tools.rollout import RECORDER_MODULE, Child, node_command

pytestmark = [pytest.mark.ros]

FS_BYTES = 2 * 1024 * 1024


@pytest.fixture
def small_fs(tmp_path):
    """A 2 MiB tmpfs, mounted for the test and unmounted after it."""
    d = tmp_path / 'small'
    d.mkdir()
    if os.geteuid() != 0:
        pytest.skip('mounting a 2 MiB tmpfs needs root (the RLIMIT_FSIZE test runs anyway)')
    r = subprocess.run(
        ['mount', '-t', 'tmpfs', '-o', f'size={FS_BYTES}', 'tmpfs', str(d)],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        pytest.skip(f'cannot mount a tmpfs here: {r.stderr.strip() or r.returncode}')
    yield d
    if subprocess.run(['umount', str(d)], capture_output=True).returncode != 0:
        subprocess.run(['umount', '-l', str(d)], capture_output=True)


def _mcap_count(bag: Path) -> int:
    """Messages through mcap's seeking reader (summary and footer needed)."""
    from mcap.reader import make_reader

    with open(next(bag.glob('*.mcap')), 'rb') as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def _meta_count(bag: Path) -> int:
    return yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information'][
        'message_count'
    ]


def _flood_recorder(h: Harness, rec: Child, *, floats: int = 500, limit_s: float = 60.0) -> int:
    """Publish observations (``floats`` values, position[0] = index) until the recorder exits."""
    node = h.node()
    JointState = msg_type('sensor_msgs/msg/JointState')
    pub = node.create_publisher(JointState, '/laser/observation', QoSProfile(depth=10))
    h.until(lambda: any(ln.startswith('RECORDING') for ln in rec.stdout_lines), 60, 'the recorder')
    h.until(lambda: pub.get_subscription_count() >= 1, 20, 'the recorder to subscribe')
    h.spin(0.3)
    i, t0 = 0, time.monotonic()
    while rec.poll() is None:
        assert time.monotonic() - t0 < limit_s, 'the recorder never stopped\n' + h.dump()
        m = JointState(position=[float(i)] + [0.5] * (floats - 1))
        m.header.stamp = time_msg((i + 1) * 1_000_000)
        m.header.frame_id = f'0:{i}'
        pub.publish(m)
        i += 1
        if i % 20 == 0:
            h.spin(0.002)
    return i


def _one_error_line(rec: Child) -> str:
    lines = [ln for ln in rec.stderr_tail if not ln.startswith('[INFO]')]
    assert len(lines) == 1 and lines[0].startswith('error: '), lines
    return lines[0]


def _bag_line_count(rec: Child) -> int:
    line = next(ln for ln in rec.stdout_lines if ln.startswith('BAG '))
    return int(line.rsplit(' ', 1)[1])


def test_recorder_on_a_full_tmpfs_closes_a_complete_bag_and_exits_with_one_line(small_fs):
    h = Harness()
    try:
        bag = small_fs / 'bag'
        rec = h.start('recorder', RECORDER_MODULE, {'bag': str(bag)})
        sent = _flood_recorder(h, rec)
        assert h.wait_exit(rec, 30) == 1, h.dump()  # stopped by itself, no signal, no hang
    finally:
        h.close()
    err = _one_error_line(rec)
    assert 'No space left on device' in err and 'closed and complete' in err, err
    assert 'Traceback' not in '\n'.join(rec.stderr_tail)
    n = _bag_line_count(rec)
    # complete: rosbags (metadata.yaml + MCAP summary) and mcap's seeking reader read it all
    got = [int(m.position[0]) for t, _, m in read_bag(bag) if t == '/laser/observation']
    assert got == list(range(len(got))) and len(got) == n == _mcap_count(bag) == _meta_count(bag)
    assert f'complete with {n} messages' in err
    assert n < sent
    size = next(bag.glob('*.mcap')).stat().st_size
    assert size > 0.8 * FS_BYTES, f'the reserve held back too much: {size} of {FS_BYTES} bytes used'
    assert not list(bag.glob('*.tmp')), 'no half-written metadata.yaml.tmp'
    print(f'DISK FULL (tmpfs 2 MiB): {n} of {sent} observations in a complete bag of {size} bytes')


def test_bag_writer_on_a_full_tmpfs_every_compression_and_the_reserve_given_back(small_fs):
    from rosbags.typesys import Stores, get_typestore

    from sim_bridge.bag import BagWriteError, BagWriter

    ts = get_typestore(Stores.ROS2_JAZZY)
    String = ts.types['std_msgs/msg/String']
    # a normal close gives the reserve back: the file holds no blocks beyond its end
    with BagWriter(small_fs / 'small_bag') as w:
        w.add_topic('/a', 'std_msgs/msg/String')
        for i in range(100):
            w.write(
                '/a', bytes(ts.serialize_cdr(String(data=f'{i}' * 50), 'std_msgs/msg/String')), i
            )
    f = next((small_fs / 'small_bag').glob('*.mcap'))
    assert f.stat().st_blocks * 512 < f.stat().st_size + 4096 * 2
    for comp in (None, 'zstd', 'lz4'):
        bag = small_fs / f'bag_{comp}'
        w = BagWriter(bag, compression=comp, chunk_size=16 * 1024)
        for t in ('/a', '/b', '/c'):
            w.add_topic(t, 'std_msgs/msg/String')
        i = 0
        with pytest.raises(BagWriteError) as exc:
            while True:
                data = bytes(
                    ts.serialize_cdr(String(data=os.urandom(200).hex()), 'std_msgs/msg/String')
                )
                w.write(('/a', '/b', '/c')[i % 3], data, i)
                i += 1
        e = exc.value
        assert e.complete and e.messages == i and e.errno == 28, str(e)
        with pytest.raises(BagWriteError):
            w.write('/a', data, i)  # refused, counted
        assert w.dropped == 2 and e.dropped == 2
        w.close()  # already closed: nothing to do
        got = [(t, m.data) for t, _, m in read_bag(bag)]
        assert len(got) == i == _mcap_count(bag) == _meta_count(bag)
        import shutil

        shutil.rmtree(bag)  # room for the next one


def test_recover_onto_a_full_disk_is_one_line_and_leaves_a_complete_prefix(small_fs, tmp_path):
    """`laser-bag recover --out` on a disk that fills up: exit 2, one line; what it wrote is a
    complete bag (the same reserve), never a corrupt one."""
    from rosbags.typesys import Stores, get_typestore

    from sim_bridge.bag import BagWriter

    ts = get_typestore(Stores.ROS2_JAZZY)
    w = BagWriter(tmp_path / 'killed')  # 3 MiB of messages, then a "crash"
    w.add_topic('/a', 'std_msgs/msg/String')
    for i in range(6000):
        w.write(
            '/a',
            bytes(
                ts.serialize_cdr(
                    ts.types['std_msgs/msg/String'](data=f'{i:08d}' + 'y' * 500),
                    'std_msgs/msg/String',
                )
            ),
            i,
        )
    w.flush()
    w.abort()
    r = subprocess.run(
        [
            sys.executable,
            '-m',
            'sim_bridge.bag',
            'recover',
            str(tmp_path / 'killed'),
            '--out',
            str(small_fs / 'rec'),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1 and 'No space left on device' in err[0], r.stderr
    got = [int(m.data[:8]) for t, _, m in read_bag(small_fs / 'rec')]
    assert (
        got == list(range(len(got)))
        and 0 < len(got) < 6000
        and _mcap_count(small_fs / 'rec') == len(got)
    )


_FSIZE = 1024 * 1024
_RLIMIT_WRAPPER = (
    'import os, resource, sys\n'
    f'resource.setrlimit(resource.RLIMIT_FSIZE, ({_FSIZE}, {_FSIZE}))\n'
    'os.execv(sys.executable, [sys.executable] + sys.argv[1:])\n'
)


def test_recorder_at_a_file_size_limit_cuts_back_to_its_last_chunk_and_recover_reads_it(tmp_path):
    """EFBIG: the blocks were reserved, yet the write is refused (the limit is on the file's size):
    the cut-back path. No mount needed."""
    h = Harness()
    bag = tmp_path / 'bag'
    cmd = node_command(RECORDER_MODULE, {'bag': str(bag)})
    try:
        rec = Child(
            'recorder',
            [sys.executable, '-c', _RLIMIT_WRAPPER] + cmd[1:],
            h.env,
            h.events,
            cwd=str(REPO),
        )
        rec.stderr_tail = __import__('collections').deque(maxlen=2000)
        h.children.append(rec)
        sent = _flood_recorder(h, rec)
        assert h.wait_exit(rec, 30) == 1, h.dump()
    finally:
        h.close()
    err = _one_error_line(rec)
    assert (
        'File too large' in err and 'laser-bag recover' in err and 'last complete chunk' in err
    ), err
    n = _bag_line_count(rec)
    assert 0 < n < sent and _meta_count(bag) == n
    mcap = next(bag.glob('*.mcap'))
    assert mcap.stat().st_size <= _FSIZE
    from sim_bridge.bag import bag_info

    info = bag_info(bag)
    assert not info['complete'] and info['message_count'] == n
    assert f'at byte {mcap.stat().st_size} of {mcap.stat().st_size}' in info['errors'][0], (
        'cut at a record boundary: nothing half-written at the end'
    )
    r = subprocess.run(
        [
            sys.executable,
            '-m',
            'sim_bridge.bag',
            'recover',
            str(bag),
            '--out',
            str(tmp_path / 'rec'),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    got = [
        int(m.position[0]) for t, _, m in read_bag(tmp_path / 'rec') if t == '/laser/observation'
    ]
    assert got == list(range(n))
    print(f'FILE SIZE LIMIT (1 MiB): {n} of {sent} observations up to the last chunk, recovered')


def test_a_normal_close_gives_the_reserve_back(tmp_path):
    """On the disk the tests run on (not only tmpfs): no blocks held beyond the end of the file."""
    from rosbags.typesys import Stores, get_typestore

    from sim_bridge.bag import BagWriter

    ts = get_typestore(Stores.ROS2_JAZZY)
    data = bytes(
        ts.serialize_cdr(ts.types['std_msgs/msg/String'](data='x' * 500), 'std_msgs/msg/String')
    )
    w = BagWriter(tmp_path / 'bag')
    w.add_topic('/a', 'std_msgs/msg/String')
    for i in range(1000):
        w.write('/a', data, i)
    f = next((tmp_path / 'bag').glob('*.mcap'))
    reserved = f.stat().st_blocks * 512 - f.stat().st_size
    w.close()
    st = f.stat()
    assert st.st_blocks * 512 < st.st_size + 16 * 1024, (reserved, st.st_blocks * 512, st.st_size)
    print(
        f'reserve while recording: {reserved} bytes beyond the end; after close: '
        f'{st.st_blocks * 512 - st.st_size}'
    )
