"""Recording: the MCAP recorder node (``mcap_recorder``), the bag format, the crash-safe writer,
the damage-tolerant reader, recovery and the ``laser-bag`` CLI.

    format.py         constants, schemas (typestore), type hashes, offered-QoS YAML
    writer.py         BagWriter: crash-safe, disk-full-safe rosbag2 MCAP writer
    reader.py         bag files, summary index, damage-tolerant record stream, bag_info
    recover.py        recover(): what survived, into a new valid bag
    cli.py            laser-bag info / recover
    recorder_node.py  mcap_recorder: every topic of a run into one bag

The names below are the package's API; ``from sim_bridge.bag import BagWriter`` is the same class
as ``sim_bridge.bag.writer.BagWriter``.
"""

from sim_bridge.bag.format import default_qos_yaml, qos_profile_yaml
from sim_bridge.bag.reader import (
    DamagedChunk,
    FrameScan,
    bag_info,
    iter_frames,
    missing_bag_files,
    read_index,
    resolve_bag_files,
)
from sim_bridge.bag.recover import RecoveryReport, recover
from sim_bridge.bag.writer import BagWriteError, BagWriter

__all__ = [
    "BagWriteError",
    "BagWriter",
    "RecoveryReport",
    "recover",
    "bag_info",
    "qos_profile_yaml",
    "default_qos_yaml",
    "resolve_bag_files",
    "missing_bag_files",
    "DamagedChunk",
    "FrameScan",
    "iter_frames",
    "read_index",
]
