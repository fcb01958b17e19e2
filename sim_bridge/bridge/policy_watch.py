"""The policy node a bridge runs with, as its ``/diagnostics`` identity tells it: which status is
ours (the one whose ``action_topic`` is our chunk topic: other robots' policy nodes, and a fleet
node's other robots, share ``/diagnostics``), whether its sizes fit the simulation (else the run
must not start), its chunk length ``h``, the task it was trained on, and how many readers its
chunks reach (start-up waits until the recorder is one of them).
"""

from __future__ import annotations

from typing import Any

from laser_ros.policy_node import STATUS_NAME as POLICY_STATUS


def statuses(msg: Any) -> dict[str, list[dict[str, str]]]:
    """A DiagnosticArray's statuses as ``name -> [key-values]``."""
    out: dict[str, list[dict[str, str]]] = {}
    for st in msg.status:
        out.setdefault(st.name, []).append({kv.key: kv.value for kv in st.values})
    return out


class PolicyWatch:
    """The identity of the policy node that answers ``chunk_topic`` (module doc)."""

    def __init__(self, sim: Any, chunk_topic: str, log: Any) -> None:
        self.sim, self.chunk_topic, self.log = sim, chunk_topic, log
        self.identity: dict[str, str] | None = None
        self.horizon: int | None = None

    @property
    def env(self) -> str:
        """The env the policy node says its policy was trained on ('' before its identity)."""
        return (self.identity or {}).get('env', '')

    @property
    def chunk_readers(self) -> int:
        return int((self.identity or {}).get('action_chunk_subscribers', '0') or 0)

    def ours(self, by_name: dict[str, list[dict[str, str]]]) -> dict[str, str] | None:
        """Our policy node's identity in one /diagnostics message (None: not in it). A fleet
        node's robot status whose chunk topic is ours gives the readers of our chunks."""
        ident = next(
            (
                v
                for v in by_name.get(POLICY_STATUS, [])
                if v.get('action_topic', self.chunk_topic) == self.chunk_topic
            ),
            None,
        )
        if ident is None:
            return None
        for name, values in by_name.items():
            if name.startswith(POLICY_STATUS + '/'):
                for v in values:
                    if v.get('action_topic') == self.chunk_topic:
                        ident['action_chunk_subscribers'] = v.get('action_chunk_subscribers', '0')
        return ident

    def update(self, v: dict[str, str]) -> str | None:
        """Take the identity ``v``; the one-line reason the run must not start (sizes that do
        not fit the simulation), else None."""
        try:
            od, ad, h = int(v['obs_dim']), int(v['action_dim']), int(v['horizon'])
        except (KeyError, ValueError):
            return None
        sim = self.sim
        if od != sim.obs_dim or ad != sim.action_dim:
            return (
                f"policy checkpoint {v.get('checkpoint', '?')} (trained for {v.get('env') or '?'}) "
                f'expects observations of {od} and actions of {ad} values; {sim.env_name} has '
                f'observations of {sim.obs_dim} and actions of {sim.action_dim}: not starting'
            )
        self.horizon = h
        self._check_task(v.get('env', ''))
        if self.identity is None:
            self.log.info(
                f"policy node: {v.get('agent', '?')} policy for {v.get('env', '?')}, "
                f"sha256 {v.get('weights_sha256', '')[:12]}, h {h}; sizes match {sim.env_name}"
            )
        self.identity = v
        return None

    def _check_task(self, policy_env: str) -> None:
        """A policy of another task with the same sizes (task2's on task1) runs, and nothing in
        the chunks shows it: say so once per policy (its env stays in ``identity``)."""
        if policy_env and policy_env != self.sim.env_name and policy_env != self.env:
            self.log.warning(
                f'the policy node serves a policy trained on {policy_env}; this bridge runs '
                f'{self.sim.env_name} (same sizes): it runs, but its success rate is not the '
                "trained task's"
            )


def wiring_missing(b: Any) -> list[str]:
    """What the run still waits for before its first observation (``b``: the BridgeNode; empty:
    wired up): readers of the observation topic, a chunk publisher, a reader of every other
    topic where a recorder is expected (``extra_readers`` more each: a viewer cannot stand in
    for a recorder that has not matched yet) and, with ``policy_check``, the policy's identity
    with its chunks reaching as many readers."""
    p = b.p
    need = int(p['wait_for_subscribers'])
    missing = []
    n_obs = b.out.obs.get_subscription_count()
    if n_obs < need:
        missing.append(f'{n_obs}/{need} readers of {b.out.obs.topic_name}')
    if need > 0 and b.chunk_sub.get_publisher_count() < 1:
        missing.append(f'no publisher of {b.chunk_sub.topic_name}')
    extra = max(0, int(p['extra_readers']))
    per_topic = (1 if p['wait_for_recorder'] else 0) + extra
    if per_topic:
        for pub in b.out.recorder_pubs():
            n = pub.get_subscription_count()
            if n < per_topic:
                missing.append(f'{n}/{per_topic} readers of {pub.topic_name}')
    if p['policy_check']:
        if b.policy.identity is None:
            missing.append(f'no {POLICY_STATUS} identity on {b.diag_sub.topic_name}')
        else:
            want = 1 + (1 if p['wait_for_recorder'] else 0) + extra
            got = b.policy.chunk_readers
            if got < want:
                missing.append(f'policy chunks reach {got}/{want} readers')
    return missing
