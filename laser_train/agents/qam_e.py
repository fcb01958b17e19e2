"""QAM-E: QAM plus an edit policy that moves each action of the fine-tuned flow's chunk by at most
``sigma_a`` (the paper's Sec. F.2, "QAM-E"; Table 3 for ``(tau, sigma_a)``; Table 1: clip 1).

Everything of ``qam.py`` (behaviour flow, critic, adjoint matching of the action flow towards
``pi_beta exp(tau Q)``, eq. 52), and two more pieces trained in the same Adam step:

4. edit policy ``pi_omega(. | s, a)``: a squashed Gaussian on ``(s, a)`` with outputs in
   ``[-sigma_a, sigma_a]``; the acted chunk is ``a_E = clip(a + sigma_a tanh(u))``,
   ``u ~ N(mu_omega(s, a), sigma_omega(s, a)^2)``, ``a`` the fine-tuned flow's chunk (no gradient
   into the flow). Its loss is SAC's: ``E[beta log pi_omega(e | s, a) - Qbar(s, a_E)]`` with the
   critic frozen;
5. its temperature ``beta``: ``beta (H - H*)`` with ``H = -E[log pi_omega]`` (the code's form,
   ``sac_alpha_loss = 'alpha'``; SAC's ``log beta (H - H*)`` is ``'log_alpha'``), target
   ``H* = -d/2`` as in the code (``qame_entropy_per_dim = 0.5``; ``qame_target_entropy`` sets it
   explicitly).

QAM's Table 5 switches (``qam.py``: EMA reference flow, target critic for the terminal gradient,
its p90 cap, loss summed over steps) apply here unchanged.

Where the paper and the QAM code differ: the paper says only "a squashed Gaussian policy that only
outputs values in ``[-sigma_a, sigma_a]``"; the QAM code (its ``edit_actor``) is the above: the
edit is ``edit_scale`` times a tanh-Normal sample, added to the flow's action, clipped, trained by
``-Q`` plus an auto-tuned entropy term; followed here. Its log-density is that of the tanh-Normal
in ``[-1, 1]`` (before the ``sigma_a`` scaling), as there. The QAM code's best-of-N acting and
FQL-style one-step option are not part of the paper's QAM-E and are left out. The critic's next
chunk is the acting path's, edit included (as the QAM code's ``sample_actions``).

Acting (``PolicySpec.edit_scale = sigma_a``): noise ``(x_0, eps)`` of ``2d`` values, the flow's ODE
from ``x_0``, clip, the edit from ``eps`` (``eps = 0`` in the deterministic mode), clip.
"""

from __future__ import annotations

import torch

from .dsrl import Temperature, squashed_gaussian_log_prob, target_entropy, temperature_loss
from .laser import _frozen
from .qam import QAMAgent
from .qam_e_config import QAMEConfig, get_config  # its settings and their defaults

__all__ = ["QAMEAgent", "QAMEConfig", "get_config"]


def edit_policy_losses(
    logp: torch.Tensor,
    q: torch.Tensor,
    log_beta: torch.Tensor,
    target_entropy: float,
    form: str = "alpha",
) -> tuple[torch.Tensor, torch.Tensor]:
    """SAC on the edit: ``E[beta log pi - Qbar]`` (beta frozen) and the temperature loss
    ``beta (H - H*)`` (``form = 'alpha'``) or ``log beta (H - H*)``
    (``'log_alpha'``), log pi frozen."""
    beta = log_beta.exp()
    return (beta.detach() * logp - q).mean(), temperature_loss(log_beta, logp, target_entropy, form)


class QAMEAgent(QAMAgent):
    name = "qam-e"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        if cfg.qame_sigma_a <= 0:
            raise ValueError("qame_sigma_a must be > 0 (Table 3; resolve the config first)")
        super().__init__(cfg, obs_dim, action_dim, edit_scale=float(cfg.qame_sigma_a), **kw)
        d = self.spec.latent_dim
        self.sigma_a = float(cfg.qame_sigma_a)
        self.target_entropy = target_entropy(cfg.qame_target_entropy, cfg.qame_entropy_per_dim, d)
        self.edit_temperature = Temperature()
        # again: QAM's optimiser did not know the edit policy and its temperature
        self.make_optimizer()

    def networks(self):
        if (
            "edit_temperature" not in self._modules
        ):  # QAMAgent.__init__ builds an optimiser before it exists
            return super().networks()
        return {
            **super().networks(),
            "edit_actor": self.policy.edit_actor,
            "edit_temperature": self.edit_temperature,
        }

    def edit_losses(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """Items 4-5 of the module docstring on the fine-tuned flow's chunks at ``s``."""
        d = self.spec.latent_dim
        with torch.no_grad():
            a = self.policy.decode(torch.randn(s.shape[0], d, device=s.device), s).clamp(-1.0, 1.0)
        mu, log_std = self.policy.edit_actor(torch.cat([s, a], -1))
        u = mu + log_std.exp() * torch.randn_like(mu)
        logp = squashed_gaussian_log_prob(u, mu, log_std, 1.0)
        a_edit = (a + self.sigma_a * torch.tanh(u)).clamp(-1.0, 1.0)
        q = _frozen(self.critic)(s, a_edit).mean(0)
        edit_loss, temp_loss = edit_policy_losses(
            logp, q, self.edit_temperature.log_alpha, self.target_entropy, self.cfg.sac_alpha_loss
        )
        return (
            edit_loss,
            temp_loss,
            {
                "edit_q": q.detach().mean(),
                "edit_entropy": -logp.detach().mean(),
                "edit_beta": self.edit_temperature.log_alpha.detach().exp(),
                "edit_size": (a_edit - a).detach().abs().mean(),
            },
        )

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        losses, info = super().losses(batch)
        edit_loss, temp_loss, einfo = self.edit_losses(batch["observations"])
        return {**losses, "edit_actor": edit_loss, "edit_temperature": temp_loss}, {**info, **einfo}
