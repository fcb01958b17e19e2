r"""Action-chunk batches for the critic and the actors.

Built from OGBench's non-compact single-task dict (``observations``, ``actions``,
``next_observations``, ``rewards``, ``masks``, ``terminals``; ``terminals == 1`` marks the last
transition of each episode, ``masks == 0`` a transition at which the task is solved). For a
transition index ``t`` drawn uniformly over all transitions and a chunk length ``h``:

* ``actions[b] = (a_t, ..., a_{t+h-1})``; positions past the end of ``t``'s episode repeat the last
  in-episode action and have ``valid = 0`` (``valid = 1`` inside the episode). A success does not
  cut the action chunk: the actions after it are real behaviour, only the return stops there.
* The return is counted over ``n`` steps, ``n = min(h, e - t + 1)`` where ``e >= t`` is the first
  index that is either the episode's last transition or a success (``masks[e] == 0``; that
  transition's reward is included, nothing after it)::

      rewards[b]   = R_t^(n) = sum_{j<n} gamma^j r_{t+j}
      next_obs[b]  = s' = next_observations[t+n-1]            (the state n steps ahead)
      discounts[b] = gamma^n * masks[t+n-1]
      horizon_steps[b] = n

  so the critic target (docs/algorithm.md, critic; the paper's eq. 2 with chunking, eq. 48) is

      y = R_t^(n) + discounts * (mean_k Q'_k(s', a') - rho * std_k Q'_k(s', a')),

  with ``a'`` the next chunk from the policy at ``s'``. A full chunk without success has
  ``discounts = gamma^h``; after a success it is 0.

The one deliberate detail: a chunk truncated by the episode's end bootstraps with ``gamma^n``, not
``gamma^h``: the bootstrap state is ``n`` steps ahead, so the discount is that of ``n`` steps
(OGBench's episodes end at a time limit, not in a terminal state, hence ``masks = 1`` there and
the bootstrap is kept). With ``h = 1`` this is the ordinary transition
``(s_t, a_t, r_t, s_{t+1}, gamma * masks_t)``.

``targets = 'whole-chunk'`` builds the batches as the authors' released code does (their
``sample_sequence``) instead:

* the return runs over every step of the chunk inside the episode, past a success
  (``rewards[b] = sum_{j<m} gamma^j r_{t+j}``, ``m = min(h, e_ep - t + 1)``);
* ``masks`` is the minimum over those ``m`` steps and the bootstrap factor is always the full
  chunk's, ``discounts[b] = gamma^h * min_j masks[t+j]``;
* a chunk that crosses its episode's end (``m < h``) gets ``weight[b] = 0`` and ``valid[b] = 0`` at
  every position: it counts in neither the critic's TD loss nor the decoder's flow-matching loss
  (``weight`` is 1 for every chunk with ``targets = 'to-success'``, whose truncation is exact).

Sampling is vectorised (per-index episode end and stop index precomputed once), and the RNG is
``np.random.Generator(PCG64(seed))``; :meth:`ChunkSampler.get_state` / :meth:`set_state` make a
resumed run draw exactly the same batches.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

__all__ = ['ChunkSampler', 'TARGETS', 'chunk_stop_indices']

TARGETS = ('to-success', 'whole-chunk')

_REQUIRED = ('observations', 'actions', 'next_observations', 'rewards', 'masks', 'terminals')


def chunk_stop_indices(terminals: np.ndarray, masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per transition ``t``: (index of its episode's last transition, first index >= t that is an
    episode end or a success). The dataset's last transition counts as an episode end."""
    n = len(terminals)
    idx = np.arange(n)
    ends = np.flatnonzero(np.asarray(terminals) > 0.5)
    if len(ends) == 0 or ends[-1] != n - 1:
        ends = np.append(ends, n - 1)
    ep_end = ends[np.searchsorted(ends, idx)]
    stops = np.union1d(ends, np.flatnonzero(np.asarray(masks) == 0))
    stop = stops[np.searchsorted(stops, idx)]
    return ep_end.astype(np.int64), stop.astype(np.int64)


class ChunkSampler:
    """Uniform sampler of length-``horizon`` action chunks with ``n``-step
    returns (see module doc)."""

    def __init__(
        self, dataset: dict, horizon: int, gamma: float, seed: int, targets: str = "to-success"
    ):
        missing = [k for k in _REQUIRED if k not in dataset]
        if missing:
            raise KeyError(
                f'ChunkSampler: dataset lacks {", ".join(missing)} (use a single-task OGBench '
                'dataset)'
            )
        if int(horizon) < 1:
            raise ValueError(f'horizon must be >= 1, got {horizon}')
        if not 0.0 < float(gamma) <= 1.0:
            raise ValueError(f'gamma must be in (0, 1], got {gamma}')
        if targets not in TARGETS:
            raise ValueError(f'targets must be one of {TARGETS}, got {targets!r}')
        self.targets = targets
        self.horizon = int(horizon)
        self.gamma = float(gamma)
        self.seed = int(seed)

        obs = np.asarray(dataset['observations'])
        self.size = int(len(obs))
        if self.size == 0:
            raise ValueError('ChunkSampler: empty dataset')
        for k in _REQUIRED:
            if len(dataset[k]) != self.size:
                raise ValueError(
                    f'ChunkSampler: {k} has {len(dataset[k])} rows, observations has {self.size}'
                )
        self._obs = np.ascontiguousarray(obs, dtype=np.float32)
        self._next_obs = np.ascontiguousarray(dataset['next_observations'], dtype=np.float32)
        actions = np.asarray(dataset['actions'], dtype=np.float32)
        self._act = np.ascontiguousarray(actions.reshape(self.size, -1))
        self._rewards = np.asarray(dataset['rewards'], dtype=np.float64).reshape(self.size)
        self._masks = np.asarray(dataset['masks'], dtype=np.float64).reshape(self.size)
        terminals = np.asarray(dataset['terminals']).reshape(self.size)

        ep_end, stop = chunk_stop_indices(terminals, self._masks)
        h = self.horizon
        idx = np.arange(self.size)
        # actions / valid: up to the episode's end; return / bootstrap: up to end or success
        self._n_act = np.minimum(h, ep_end - idx + 1).astype(np.int64)
        whole = targets == "whole-chunk"
        self._n = self._n_act if whole else np.minimum(h, stop - idx + 1).astype(np.int64)
        self._gamma_pow = self.gamma ** np.arange(h + 1, dtype=np.float64)
        self._offsets = np.arange(h, dtype=np.int64)
        self.rng = np.random.Generator(np.random.PCG64(self.seed))

    @property
    def obs_dim(self) -> int:
        return int(self._obs.shape[1])

    def observation_range(self) -> dict[str, Any]:
        """The training observations' per-dimension minimum and maximum (the policy file keeps
        them: a deployed node counts, or refuses, observations far outside what it learned on)."""
        return {
            "low": [float(v) for v in self._obs.min(axis=0)],
            "high": [float(v) for v in self._obs.max(axis=0)],
            "transitions": self.size,
        }

    @property
    def action_dim(self) -> int:
        return int(self._act.shape[1])

    def sample_indices(self, batch_size: int) -> np.ndarray:
        return self.rng.integers(0, self.size, size=int(batch_size), dtype=np.int64)

    def gather(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """The batch (NumPy, float32) for given transition indices ``t``."""
        t = np.asarray(t, dtype=np.int64)
        j = self._offsets[None, :]  # (1, h)
        n_act = self._n_act[t][:, None]  # (B, 1)
        n = self._n[t]  # (B,)
        valid = j < n_act  # (B, h)
        act_idx = t[:, None] + np.minimum(j, n_act - 1)  # pad with the last in-episode action
        actions = self._act[act_idx]  # (B, h, A)

        ret_idx = t[:, None] + np.minimum(j, n[:, None] - 1)
        counted = j < n[:, None]
        rewards = (self._rewards[ret_idx] * self._gamma_pow[None, :-1] * counted).sum(axis=1)
        last = t + n - 1
        if self.targets == "whole-chunk":
            mask = np.where(counted, self._masks[ret_idx], 1.0).min(axis=1)
            discounts = self._gamma_pow[self.horizon] * mask
            weight = (n == self.horizon).astype(np.float32)
            valid = np.broadcast_to(weight[:, None], valid.shape)
        else:
            discounts = self._gamma_pow[n] * self._masks[last]
            weight = np.ones(len(t), dtype=np.float32)
        return {
            'observations': self._obs[t],
            'actions': actions,
            'valid': valid.astype(np.float32),
            'weight': weight,
            'rewards': rewards.astype(np.float32),
            'next_observations': self._next_obs[last],
            'discounts': discounts.astype(np.float32),
            'horizon_steps': n.astype(np.float32),
        }

    def sample(
        self, batch_size: int, device: torch.device | str | None = None
    ) -> dict[str, torch.Tensor]:
        """A batch of ``batch_size`` chunks as float32 torch tensors (shapes in the module doc)."""
        batch = self.gather(self.sample_indices(batch_size))
        out = {k: torch.from_numpy(v) for k, v in batch.items()}
        if device is not None:
            out = {k: v.to(device) for k, v in out.items()}
        return out

    # -- resumable RNG ----------------------------------------------------------------------

    def get_state(self) -> dict:
        """JSON-serialisable RNG state (128-bit integers as decimal strings)."""
        st = self.rng.bit_generator.state
        return {
            'bit_generator': st['bit_generator'],
            'state': str(st['state']['state']),
            'inc': str(st['state']['inc']),
            'has_uint32': int(st['has_uint32']),
            'uinteger': int(st['uinteger']),
            'size': self.size,
            'horizon': self.horizon,
        }

    def set_state(self, state: dict) -> None:
        """Restore :meth:`get_state`'s output (refuses a state taken on
        another dataset size/horizon)."""
        if state.get('bit_generator', 'PCG64') != 'PCG64':
            raise ValueError(
                f"ChunkSampler.set_state: expected a PCG64 state, got {state.get('bit_generator')}"
            )
        for key, mine in (('size', self.size), ('horizon', self.horizon)):
            if key in state and int(state[key]) != mine:
                raise ValueError(
                    f'ChunkSampler.set_state: state is for {key}={state[key]}, this sampler has '
                    f'{mine}'
                )
        self.rng.bit_generator.state = {
            'bit_generator': 'PCG64',
            'state': {'state': int(state['state']), 'inc': int(state['inc'])},
            'has_uint32': int(state['has_uint32']),
            'uinteger': int(state['uinteger']),
        }
