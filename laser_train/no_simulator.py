"""Training on a robot's own recordings: a dataset with no simulator behind it.

``laser-train train --dataset X.npz`` without ``--env``, on a file that carries its own rewards
and masks (``laser-data from-bags`` with a mapping), trains any agent on whatever sizes the data
has (``Config.env`` is ''):

* the task-specific settings (chunk length ``horizon``, ``rho``, the baselines' Table 3 fields)
  default to cube-single-play's (``config.NO_SIMULATOR_DEFAULTS``); ``--set`` fits them;
* actions outside [-1, 1] are mapped into it per dimension, ``a' = 2 (a - low) / (high - low) - 1``
  with the training data's ``low``/``high`` (``action_scale``); the policy file records them and
  the policy node maps each chunk back (``laser_train.acting.PolicyServer.set_action_scale``);
* there is nothing to roll out: instead, every logged row of ``train_metrics.csv`` (and
  TensorBoard) carries held-out numbers on a fixed batch of the ``-val.npz`` file
  (``Validation``): the flow's BC loss (``val_bc``), the critic's TD error (``val_td``), Q of the
  data's chunks against the policy's (``val_q_data``, ``val_q_policy``) and how far the policy's
  chunks are from the data's (``val_action_gap``, mean absolute difference in [-1, 1] units);
* the control period of a chunk's points is the dataset's own (its sidecar's ``control_dt``).
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
import torch

VAL_BATCH = 512  # rows of the fixed validation batch
VAL_SEED = 12345  # its rows and the noise of its losses: the same at every logged step


def action_scale(actions: np.ndarray) -> dict[str, list[float]] | None:
    """The per-dimension ``low``/``high`` of the data's actions when any lies outside [-1, 1]
    (None: the actions are already the policy's range). A dimension that never moves keeps a
    width of 2, so that it maps to itself shifted."""
    a = np.asarray(actions, dtype=np.float64).reshape(len(actions), -1)
    if np.abs(a).max() <= 1.0:
        return None
    low, high = a.min(axis=0), a.max(axis=0)
    flat = high - low < 1e-9
    low, high = np.where(flat, low - 1.0, low), np.where(flat, high + 1.0, high)
    return {"low": [float(x) for x in low], "high": [float(x) for x in high]}


def normalise(dataset: dict, scale: dict[str, list[float]] | None) -> dict:
    """``dataset`` with its actions mapped into [-1, 1] by ``scale`` (None: unchanged)."""
    if scale is None:
        return dataset
    low, high = np.asarray(scale["low"]), np.asarray(scale["high"])
    a = np.asarray(dataset["actions"], dtype=np.float64)
    out = dict(dataset)
    out["actions"] = np.clip(2.0 * (a - low) / (high - low) - 1.0, -1.0, 1.0).astype(np.float32)
    return out


def _sidecar(dataset_path: str) -> dict[str, Any]:
    """The ``X.json`` that ``laser-data from-bags`` wrote beside ``X.npz`` ({} where none)."""
    path = dataset_path[: -len(".npz")] + ".json" if dataset_path.endswith(".npz") else ""
    try:
        doc = json.loads(open(path).read()) if path and os.path.isfile(path) else {}
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def recording(dataset_path: str) -> dict[str, Any] | None:
    """What a served policy needs to meet the robot where its data came from: the mapping's
    observation fields (in order), its action field, how episodes were told apart, and the
    message type of each of those topics (from the sidecar). The policy file records it, and
    ``laser_robot_adapter`` assembles observations and fills commands by it. None: the dataset
    has no such sidecar (a file written some other way)."""
    doc = _sidecar(dataset_path)
    mapping = doc.get("mapping")
    if not isinstance(mapping, dict) or not mapping.get("observations"):
        return None
    types: dict[str, str] = {}
    for bag in doc.get("bags") or []:
        types.update((bag or {}).get("types") or {})
    fields = [*mapping["observations"], mapping.get("action", "")]
    wanted = {f.partition(":")[0] for f in fields} | {mapping.get("episode_topic") or ""}
    return {
        "observations": list(mapping["observations"]),
        "action": mapping.get("action", ""),
        "episode_topic": mapping.get("episode_topic") or "",
        "episode_gap_s": float(mapping.get("episode_gap_s") or 0.0),
        "types": {t: types[t] for t in sorted(wanted) if t in types},
    }


def control_dt(dataset_path: str) -> float:
    """Seconds per action: the sidecar ``X.json``'s ``control_dt`` where it records one."""
    try:
        dt = float(_sidecar(dataset_path).get("control_dt", 0.05))
    except (ValueError, TypeError):
        dt = 0.05
    return dt if 0 < dt <= 3600 else 0.05


class Validation:
    """Held-out numbers of an agent on one fixed batch of the validation set (module doc)."""

    def __init__(self, val_dataset: dict | None, cfg: Any):
        from .batches import ChunkSampler

        self.batch = None
        self.unavailable: set[str] = set()
        if val_dataset is None or len(val_dataset["observations"]) == 0:
            return
        sampler = ChunkSampler(
            val_dataset, cfg.horizon, cfg.gamma, seed=VAL_SEED, targets=cfg.chunk_targets
        )
        self.batch = sampler.sample(min(VAL_BATCH, sampler.size))
        self.cfg = cfg

    @torch.no_grad()
    def metrics(self, agent: Any) -> dict[str, float]:
        if self.batch is None:
            return {}
        b = self.batch
        s, a = b["observations"], b["actions"]
        n = s.shape[0]
        out: dict[str, float] = {}
        with torch.random.fork_rng(devices=[]):  # the training stream is not touched
            torch.manual_seed(VAL_SEED)
            gen = torch.Generator().manual_seed(VAL_SEED)
            policy = agent.policy
            was = policy.training
            policy.eval()
            try:
                chunk, _ = policy.act(s, False, gen)
                nxt, _ = policy.act(b["next_observations"], False, gen)
                valid = b["valid"].unsqueeze(-1)
                out["val_action_gap"] = float(
                    ((chunk - a).abs() * valid).sum() / (valid.sum() * a.shape[-1])
                )
                self._try(out, "val_bc", lambda: self._bc(policy, s, a, b["valid"]))
                critic = getattr(agent, "critic", None)
                if critic is not None:
                    self._try(out, "val_q_data", lambda: critic(s, a.reshape(n, -1)).mean())
                    self._try(out, "val_q_policy", lambda: critic(s, chunk.reshape(n, -1)).mean())
                    self._try(out, "val_td", lambda: self._td(agent, b, nxt))
            finally:
                policy.train(was)
        return out

    def _try(self, out: dict[str, float], name: str, fn) -> None:
        """One metric; an agent whose networks do not fit it (another critic's signature) just
        goes without it."""
        if name in self.unavailable:
            return
        try:
            out[name] = float(fn())
        except (TypeError, RuntimeError, AttributeError, ValueError):
            self.unavailable.add(name)

    @staticmethod
    def _bc(policy: Any, s: torch.Tensor, a: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        from .agents.bc import decoder_flow_matching_loss

        if getattr(policy.spec, "acting", "flow") != "flow":
            raise TypeError("no flow decoder")
        return decoder_flow_matching_loss(policy, s, a, valid)

    def _td(self, agent: Any, batch: dict, a_next: torch.Tensor) -> torch.Tensor:
        from .agents.critic import chunked_td_loss

        target = getattr(agent, "target_critic", None)
        if target is None:
            raise AttributeError("no target critic")
        loss, _ = chunked_td_loss(
            agent.critic, target, batch, a_next, self.cfg.rho, self.cfg.std_mode
        )
        return loss
