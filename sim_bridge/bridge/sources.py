"""Who else publishes on a bridge's topics: a second policy node answering its observations, a
second bridge publishing observations on the same topic. Either makes the run two runs mixed
into one bag; ``SourceWatch`` collects the evidence (a second answer to one observation, another
bridge's status, the graph's publisher counts), reports it (one throttled ERROR line each,
``source_problem`` on /diagnostics) and keeps what sticks, so the bridge can end such a run with
exit status 5 (``EXIT_MIXED_SOURCES``) whatever the graph says later.
"""

from __future__ import annotations

import time
from typing import Any

from laser_ros.policy_messages import one_line


class SourceWatch:
    """The evidence of other sources on one bridge's topics (module doc)."""

    def __init__(self, log: Any, obs_pub: Any, chunk_sub: Any, bridge_id: str) -> None:
        self.log, self.obs_pub, self.chunk_sub, self.bridge_id = log, obs_pub, chunk_sub, bridge_id
        self.other_bridges: dict[str, float] = {}
        self.chunk_publishers = 0
        self.observation_publishers = 0
        self.problems: dict[str, str] = {}
        # kinds of evidence that stick: the run mixed sources, whatever the graph says later
        self.evidence: dict[str, str] = {}

    def report(self, kind: str, text: str) -> None:
        """A problem with who publishes on our topics (``kind``: duplicates, other_bridges,
        graph): ERROR (throttled), /diagnostics level 2 with ``source_problem``. Evidence (a
        second answer, another bridge) sticks; the graph count's lasts while the count does."""
        text = one_line(text)
        self.problems[kind] = text
        if kind in ('duplicates', 'other_bridges'):
            self.evidence[kind] = text
        self.log.error(f'mixed sources: {text}', throttle_duration_sec=5.0)

    @property
    def problem(self) -> str:
        return one_line('; '.join(self.problems.values()), 900)

    def on_bridge_status(self, v: dict[str, str]) -> None:
        """Another bridge's status: one on our observation topic means two simulations whose
        observations the policy answers alike -- their stamps collide, the runs mix."""
        other = v.get('bridge_id', '')
        if not other or other == self.bridge_id:
            return
        if v.get('observation_topic') != self.obs_pub.topic_name:
            return  # another robot of a fleet, on its own topics
        if other not in self.other_bridges:
            self.report(
                'other_bridges',
                f'another sim_bridge_node ({other}) publishes observations on '
                f'{self.obs_pub.topic_name}: the policy answers both, their '
                'stamps collide and the runs mix; give each bridge its own '
                'topics (a namespace: laser_ros.fleet)',
            )
        self.other_bridges[other] = time.monotonic()

    def second_answer(self, duplicates: int, stamp: int, frame: str) -> None:
        """A chunk for an observation already answered: a second source of chunks (or a second
        bridge whose observations share our stamps)."""
        self.report(
            'duplicates',
            f'{duplicates} observations answered twice (the last: '
            f'{stamp} ns, frame {frame!r}): a second publisher of '
            f'{self.chunk_sub.topic_name} answers them '
            f'({self.chunk_sub.get_publisher_count()} matched), or a '
            f'second bridge publishes on {self.obs_pub.topic_name}; the '
            'bridge applies whichever chunk arrives first',
        )

    def check_graph(self) -> None:
        """Graph query, at each diagnostics period: more than one publisher of our chunk topic
        is an error (unless it is one node restarting: then the duplicates say so)."""
        n = self.chunk_sub.get_publisher_count()
        if n > 1 and n != self.chunk_publishers:
            self.report(
                'graph',
                f'{n} publishers of {self.chunk_sub.topic_name}: more than one '
                'policy node answers this bridge (a restarted node\'s '
                'predecessor can linger in the graph for a few seconds)',
            )
        elif n <= 1:
            self.problems.pop('graph', None)
        self.chunk_publishers = n
        # a second bridge on our observation topic shows in the graph before its status does
        m = self.obs_pub.get_publisher_count()
        if m is None:
            return
        if m > 1 and m != self.observation_publishers:
            self.report(
                'observation_graph',
                f'{m} publishers of {self.obs_pub.topic_name}: another node (a second '
                'sim_bridge_node?) publishes observations on this bridge\'s topic; the policy '
                'answers both, their stamps collide and the runs mix',
            )
        elif m <= 1:
            self.problems.pop('observation_graph', None)
        self.observation_publishers = m
