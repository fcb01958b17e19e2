"""Drop accounting from publication sequence numbers (``SequenceGaps``, the policy node's
``dropped_observations``): exact with one publisher, a lower bound with two.

The streams are simulated (two publishers numbering 1, 2, 3, ... interleaved at random, bursts
of samples overwritten in a keep-last queue), so the counter's logic is checked on a known truth
without DDS timing."""

from __future__ import annotations

import random

import pytest

from laser_ros.comm.node import SequenceGaps

pytestmark = [pytest.mark.ros]


def _stream(seed: int, publishers: int, n: int = 5000, drop: float = 0.1, burst: int = 20):
    """``(received sequence numbers, samples lost)``; the first and the last sample of every
    publisher always arrive (losses outside them are not counted, by design)."""
    rng = random.Random(seed)
    nxt = [1] * publishers
    sent = []
    while any(x <= n for x in nxt):
        p = rng.choice([i for i in range(publishers) if nxt[i] <= n])
        sent.append((p, nxt[p]))
        nxt[p] += 1
    keep = [True] * len(sent)
    i = 0
    while i < len(sent):
        if rng.random() < drop / burst:
            k = rng.randint(1, 2 * burst)
            for j in range(i, min(i + k, len(sent))):
                keep[j] = sent[j][1] in (1, n)
            i += k
        else:
            i += 1
    got = [s for (_p, s), k in zip(sent, keep) if k]
    return got, len(sent) - len(got)


def _count(got, publishers: int) -> int:
    gaps = SequenceGaps(lambda: publishers)
    for s in got:
        gaps.see(s)
    return gaps.lost


@pytest.mark.parametrize("seed", range(5))
def test_one_publisher_is_counted_exactly(seed):
    got, lost = _stream(seed, 1)
    assert lost > 0 and _count(got, 1) == lost


def test_two_publishers_give_a_lower_bound():
    """Never more than were lost, and close to all of them (the lanes sort the two streams)."""
    shortfall = []
    for seed in range(10):
        got, lost = _stream(seed, 2)
        counted = _count(got, 2)
        assert counted <= lost
        shortfall.append((lost - counted) / lost)
    assert max(shortfall) <= 0.05
