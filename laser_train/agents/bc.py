"""Flow-matching behaviour cloning: the LASER decoder alone (eq. 8, decoded by eq. 47).

The latent prior is ``q_L = U(B_l^d)`` (not a Gaussian), so this is exactly LASER's decoder and
the BC row of every comparison. Acting samples ``z ~ q_L`` (or ``z = 0``), decodes, clips.
"""

from __future__ import annotations

import torch

from ..flows import sample_uniform_ball
from .base import Agent


def decoder_flow_matching_loss(
    policy, s: torch.Tensor, actions: torch.Tensor, valid: torch.Tensor
) -> torch.Tensor:
    """Eq. (8): ``E |v_dec(x_t, t; s) - (x1 - x0)|^2``, ``x0 ~ q_L``, ``x1 = a`` (clipped to
    ±(1-1e-5)), ``x_t = (1-t) x0 + t x1``, ``t ~ U[0, 1]``. ``q_L`` is the policy spec's
    ``latent_prior``: the ball ``U(B_l^d)`` (LASER, BC, ReFORM) or ``N(0, I)`` (FQL and the
    other Gaussian-latent baselines).

    ``actions`` is ``(B, h, A)``; squared errors of actions past an episode's end (``valid == 0``)
    are masked out, as in the action-chunking reference (Q-chunking) codebase.
    """
    b, h, a_dim = actions.shape
    x1 = actions.reshape(b, h * a_dim).clamp(-1 + 1e-5, 1 - 1e-5)
    if policy.spec.latent_prior == "gaussian":
        x0 = torch.randn(b, h * a_dim, device=s.device)
    else:
        x0 = sample_uniform_ball(b, h * a_dim, policy.spec.ball_radius, device=s.device)
    t = torch.rand(b, 1, device=s.device)
    xt = (1 - t) * x0 + t * x1
    err = (policy.decoder(xt, t, s) - (x1 - x0)).pow(2).view(b, h, a_dim)
    return (err * valid.unsqueeze(-1)).mean()


class BCAgent(Agent):
    name = "bc"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        super().__init__(cfg, obs_dim, action_dim, latent_policy=False, **kw)
        self.make_optimizer()

    def networks(self):
        return {"decoder": self.policy.decoder}

    def update(self, batch):
        with self.compute():
            loss = decoder_flow_matching_loss(
                self.policy, batch["observations"], batch["actions"], batch["valid"]
            )
        return self.optimize({"decoder": loss})
