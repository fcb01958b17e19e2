"""MCAP replay analysis of rollout bags (``laser-analyze``).

``analyze_bag(path)`` makes one streaming pass over a bag (rosbag2 directory from our
recorder or ``ros2 bag record -s mcap``, or a lone ``.mcap``; truncated bags read up to the
last complete chunk) and returns a JSON-serialisable report; see ``cli`` for the command.
"""

from .core import CONTRACT_TOPICS, SCHEMA_VERSION, BagAnalyzer, analyze_bag, compare
from .stats import summarize, wilson_interval

__all__ = [
    "BagAnalyzer",
    "analyze_bag",
    "compare",
    "CONTRACT_TOPICS",
    "SCHEMA_VERSION",
    "summarize",
    "wilson_interval",
]
