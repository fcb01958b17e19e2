"""The lifecycle both policy nodes share: the single-robot node and the fleet (docs/ros.md).

``ManagedPolicy`` is a policy node's lifecycle state (``unconfigured``, ``inactive``, ``active``)
and the transitions that move it, whatever the node serves: ``configure`` loads and verifies the
policy (a failure is the transition's one-line reason, the node stays unconfigured),
``activate`` answers observations, ``deactivate`` stops answering, ``cleanup`` frees the model,
``shutdown`` ends the node. ``serve`` runs one: configured and active at once unless managed
(``managed:=true``: a ``laser_ros.comm`` lifecycle node, driven by the lifecycle_msgs
ChangeState/GetState services), then its loop until shutdown.
"""

from __future__ import annotations

from typing import Any


class ManagedPolicy:
    """A policy node's lifecycle. A node built on it supplies ``loaded()`` (a policy is
    installed), ``load()`` (None, or the one-line reason it failed), ``unload()``,
    ``describe()`` (the policy), ``answering()`` (what it answers, on which topics),
    ``publish_diagnostics()``, ``spin()`` (its loop until shutdown) and ``summary()``."""

    def __init__(self, node: Any, params: dict[str, Any]) -> None:
        self.node = node
        self.p = params
        self.log = node.get_logger()
        self.active = False
        for transition in node.LIFECYCLE_TRANSITIONS:
            node.on_transition(transition, getattr(self, f'on_{transition}'))

    def state(self) -> str:
        """The lifecycle state's label, as lifecycle_msgs GetState and /diagnostics say it."""
        if not self.loaded():
            return 'unconfigured'
        return 'active' if self.active else 'inactive'

    # -- transitions (managed:=true) ---------------------------------------------------------
    def on_configure(self) -> str | None:
        reason = self.load()
        if reason is None:
            self.log.info(f'configured: {self.describe()}')
        return reason

    def on_activate(self) -> str | None:
        self.active = True
        self.log.info(f'active: {self.answering()}')
        self.publish_diagnostics()
        return None

    def on_deactivate(self) -> str | None:
        self.active = False
        self.publish_diagnostics()
        return None

    def on_cleanup(self) -> str | None:
        self.active = False
        self.unload()
        import gc

        gc.collect()  # the model's tensors go now, not at some later collection
        self.publish_diagnostics()
        return None

    def on_shutdown(self) -> str | None:
        self.active = False
        return None

    def unconfigured_values(self) -> dict[str, str]:
        """What /diagnostics says of the policy while none is loaded: what configure will load."""
        return {
            'checkpoint': str(self.p['checkpoint']),
            'seed': str(self.p['seed']),
            'deterministic': str(int(bool(self.p['deterministic']))),
        }

    # -- what a node supplies ----------------------------------------------------------------
    def loaded(self) -> bool:
        raise NotImplementedError

    def load(self) -> str | None:
        raise NotImplementedError

    def unload(self) -> None:
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError

    def answering(self) -> str:
        raise NotImplementedError

    def publish_diagnostics(self) -> None:
        raise NotImplementedError

    def spin(self) -> None:
        raise NotImplementedError

    def summary(self) -> str:
        raise NotImplementedError


def serve(pn: ManagedPolicy) -> None:
    """Run ``pn`` until shutdown: not managed, it loads (a failure: SystemExit with one line)
    and answers at once; managed, it starts unconfigured and waits for ``configure``."""
    node = pn.node
    if not node.managed:
        reason = pn.load()
        if reason is not None:
            raise SystemExit(f'error: {reason}')
        pn.active = True
        pn.log.info(f'{pn.describe()}: {pn.answering()}')
    else:
        pn.log.info(
            f'managed: unconfigured; configure loads {pn.p["checkpoint"]} (lifecycle_msgs '
            f'ChangeState on {node.fully_qualified_name}/change_state)'
        )
    print('READY', flush=True)
    pn.spin()
    pn.log.info(pn.summary())
