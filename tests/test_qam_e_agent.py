"""QAM-E (Sec. F.2): QAM plus a squashed-Gaussian edit policy bounded by sigma_a (Table 3). A
missing bound, a wrong sign of the edit's Q term or a next chunk without the edit would fail
these."""

from __future__ import annotations

import math

import pytest
import torch

from laser_train.agents.qam_e import edit_policy_losses
from laser_train.config import make_config
from laser_train.policy import CheckpointError, PolicySpec, load_policy, write_policy_files

from support.baseline_support import ACT, H, OBS, small_agent, toy_batch, update_moves_every_network


def test_table3_tau_and_sigma_a_and_clip_1():
    c = make_config("cpu", agent="qam-e", env="cube-single-noisy-singletask-task1-v0").resolved()
    assert (c.qam_tau, c.qame_sigma_a, c.max_grad_norm) == (3.0, 0.5, 1.0)  # QAM-E's own column
    c = make_config("cpu", agent="qam-e", env="cube-single-play-singletask-task2-v0").resolved()
    assert (c.qam_tau, c.qame_sigma_a) == (1.0, 0.01)


def test_edit_loss_rewards_q_and_temperature_tracks_the_target():
    logp, q = torch.tensor([-1.0, -3.0]), torch.tensor([2.0, 4.0])
    log_beta = torch.tensor(math.log(0.5), requires_grad=True)
    edit, temp = edit_policy_losses(logp, q, log_beta, target_entropy=-1.0)
    assert edit.item() == pytest.approx(0.5 * -2.0 - 3.0)  # beta E[log pi] - E[Q]
    temp.backward()
    # H - H_target = 2 + 1 > 0: entropy above target, so beta must fall (gradient > 0); the code's
    # loss beta (H - H*) has the gradient beta * 3 in log beta, SAC's log beta (H - H*) 3
    assert log_beta.grad.item() == pytest.approx(0.5 * 3.0)
    log_beta.grad = None
    edit_policy_losses(logp, q, log_beta, target_entropy=-1.0, form="log_alpha")[1].backward()
    assert log_beta.grad.item() == pytest.approx(3.0)


def test_edit_target_entropy_is_minus_half_d_and_qam_switches_apply():
    agent = small_agent("qam-e")
    assert agent.target_entropy == -H * ACT / 2
    assert agent.reference is agent.behaviour_target
    assert small_agent("qam-e", qame_entropy_per_dim=1.0).target_entropy == -H * ACT
    assert small_agent("qam-e", qame_target_entropy=-2.5).target_entropy == -2.5


def test_update_moves_every_network_and_the_edit_stays_within_sigma_a():
    torch.manual_seed(0)
    agent = small_agent("qam-e", qame_sigma_a=0.2)
    update_moves_every_network(agent, toy_batch())
    s = torch.randn(64, OBS)
    w = agent.policy.draw_noise(64)
    assert w.shape == (64, 2 * H * ACT)
    a_flow = agent.policy.decode(w[:, : H * ACT], s).clamp(-1, 1)
    a, _ = agent.policy.act_from_noise(s, 5.0 * w)
    assert (
        a - agent.policy.decode(5.0 * w[:, : H * ACT], s).clamp(-1, 1)
    ).abs().max() <= 0.2 + 1e-6
    assert a.abs().max() <= 1.0 and not torch.allclose(a, a_flow)


def test_policy_file_acts_with_the_edit_and_serves_the_node(tmp_path):
    torch.manual_seed(0)
    agent = small_agent("qam-e", qame_sigma_a=0.3)
    agent.update(toy_batch())
    write_policy_files(tmp_path / "qame", agent.policy, agent.policy_metadata())
    pol, meta = load_policy(tmp_path / "qame")
    assert pol.spec.edit_scale == pytest.approx(0.3) and meta["agent"] == "qam-e"
    obs = torch.randn(3, OBS)
    a, _ = pol.act(obs, generator=torch.Generator().manual_seed(1))
    noise = torch.randn(3, 2 * H * ACT, generator=torch.Generator().manual_seed(1))
    base = agent.policy.decode(noise[:, : H * ACT], obs).clamp(-1, 1)
    mu, log_std = agent.policy.edit_actor(torch.cat([obs, base], -1))
    ref = (base + 0.3 * torch.tanh(mu + log_std.exp() * noise[:, H * ACT :])).clamp(-1, 1)
    assert torch.allclose(a.view(3, -1), ref, atol=1e-6)
    a0, _ = pol.act(obs, deterministic=True)  # deterministic: x_0 = 0, eps = 0
    base0 = agent.policy.decode(torch.zeros(3, H * ACT), obs).clamp(-1, 1)
    mu0, _ = agent.policy.edit_actor(torch.cat([obs, base0], -1))
    assert torch.allclose(a0.view(3, -1), (base0 + 0.3 * torch.tanh(mu0)).clamp(-1, 1), atol=1e-6)
    from laser_train.acting import build_traced_policy

    traced, why = build_traced_policy(pol)
    assert traced is not None, why
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    assert torch.equal(traced.act(obs[:1], False, g1)[0], pol.act(obs[:1], False, g2)[0])


def test_spec_refuses_an_edit_on_another_acting_kind():
    spec = small_agent("qam-e").spec.to_json()
    with pytest.raises(CheckpointError, match="edit_scale"):
        PolicySpec.from_json({**spec, "acting": "one_step"})
    with pytest.raises(CheckpointError, match="edit_scale"):
        PolicySpec.from_json({**spec, "edit_scale": -0.1})
