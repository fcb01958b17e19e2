"""QAM (eq. 52): adjoint matching on the action flow towards pi_beta exp(tau Q). The exact check:
a Gaussian behaviour N(m, s^2) tilted by exp(tau a) is N(m + tau s^2, s^2) (a wrong sign, a missing
tau or a factor in the lean adjoint moves the mean elsewhere)."""

from __future__ import annotations

import pytest
import torch

from laser_train.agents import make_agent
from laser_train.config import make_config

import dataclasses

from support.baseline_support import count_calls, update_moves_every_network

M, S, TAU = 0.2, 0.3, 2.0


def toy_qam(**cfg):
    c = make_config(
        "cpu",
        agent="qam",
        env="cube-single-play-singletask-task2-v0",
        horizon=1,
        rho=0.0,
        hidden_dims=(64, 64),
        num_critics=2,
        precision="fp32",
        qam_tau=TAU,
        lr=1e-3,
        **cfg,
    ).resolved()
    return make_agent(c, 1, 1)


def test_table1_clip_and_table3_tau():
    c = make_config("cpu", agent="qam", env="cube-single-play-singletask-task2-v0").resolved()
    assert c.max_grad_norm == 1.0 and c.qam_tau == 1.0
    assert (
        make_config("cpu", agent="laser", env="cube-single-play-singletask-task2-v0")
        .resolved()
        .max_grad_norm
        == 10.0
    )


def test_update_moves_every_network():
    torch.manual_seed(0)
    agent = toy_qam()
    b = 32
    batch = {
        "observations": torch.zeros(b, 1),
        "next_observations": torch.zeros(b, 1),
        "actions": (M + S * torch.randn(b, 1, 1)).clamp(-1, 1),
        "valid": torch.ones(b, 1),
        "rewards": -torch.rand(b),
        "discounts": torch.full((b,), 0.99),
    }
    update_moves_every_network(agent, batch)


# slow: QAM's adjoint matching trained to convergence on a toy; QAM's exact-shift and switch tests
# stay
@pytest.mark.slow
def test_adjoint_matching_on_the_action_flow_shifts_a_gaussian_by_tau_sigma_squared():
    torch.manual_seed(0)
    agent = toy_qam()
    opt_b = torch.optim.Adam(agent.behaviour.parameters(), lr=2e-3)
    b = 512
    s = torch.zeros(b, 1)
    for i in range(1500):  # the behaviour flow: N(0, 1) -> N(M, S^2)
        batch = {
            "observations": s,
            "actions": (M + S * torch.randn(b, 1, 1)),
            "valid": torch.ones(b, 1),
        }
        opt_b.zero_grad()
        agent.behaviour_loss(batch).backward()
        opt_b.step()
    agent.policy.decoder.load_state_dict(
        agent.behaviour.state_dict()
    )  # fine-tuning starts at pi_beta
    agent.behaviour_target.load_state_dict(
        agent.behaviour.state_dict()
    )  # the EMA reference, converged
    for critic in (agent.critic, agent.target_critic):  # Q(s, a) = a (this test's edge)
        critic.forward = lambda s_, a: a[:, 0].unsqueeze(0).expand(2, -1)
    opt = torch.optim.Adam(agent.policy.decoder.parameters(), lr=1e-3)
    for i in range(800):
        if i == 600:
            for g in opt.param_groups:
                g["lr"] = 1e-4
        opt.zero_grad()
        agent.flow_loss(torch.zeros(256, 1))[0].backward()
        opt.step()
    with torch.no_grad():
        x = agent.policy.decode(torch.randn(20000, 1), torch.zeros(20000, 1))
        xb = torch.randn(20000, 1)
        for k in range(10):
            xb = xb + 0.1 * agent.behaviour(xb, k * 0.1, torch.zeros(20000, 1))
    shift = (x.mean() - xb.mean()).item()
    print(
        f"\nQAM toy: behaviour mean {xb.mean():.3f} std {xb.std():.3f}; tilted mean {x.mean():.3f} "
        f"std {x.std():.3f}; shift {shift:.3f} (exact {TAU * xb.var().item():.3f})"
    )
    assert shift == pytest.approx(TAU * xb.var().item(), abs=0.04)
    assert x.std().item() == pytest.approx(xb.std().item(), abs=0.05)


def test_reference_flow_is_the_ema_copy_of_the_behaviour_flow():
    torch.manual_seed(0)
    agent = toy_qam()
    assert agent.reference is agent.behaviour_target and "behaviour_target" not in agent.networks()
    old = [p.detach().clone() for p in agent.behaviour_target.parameters()]
    agent.update(
        {
            "observations": torch.zeros(8, 1),
            "next_observations": torch.zeros(8, 1),
            "actions": torch.rand(8, 1, 1),
            "valid": torch.ones(8, 1),
            "rewards": -torch.rand(8),
            "discounts": torch.full((8,), 0.99),
        }
    )
    tau = agent.cfg.tau
    for o, t, b in zip(old, agent.behaviour_target.parameters(), agent.behaviour.parameters()):
        assert torch.allclose(t, o + tau * (b - o), atol=1e-7)  # Polyak at the critic's tau
    assert any(
        not torch.equal(t, b)
        for t, b in zip(agent.behaviour_target.parameters(), agent.behaviour.parameters())
    )
    # the adjoint-matching loss calls only the EMA copy: last step, N lean-adjoint VJPs, v_base
    ema, cur = count_calls(agent.behaviour_target), count_calls(agent.behaviour)
    agent.flow_loss(torch.zeros(4, 1))
    assert len(ema) == agent.spec.flow_steps + 2 and len(cur) == 0
    current = toy_qam(qam_reference="current")
    assert current.behaviour_target is None and current.reference is current.behaviour


def test_terminal_gradient_comes_from_the_target_critic():
    for which in ("target", "online"):
        agent = toy_qam(qam_adjoint_critic=which)
        target, online = count_calls(agent.target_critic), count_calls(agent.critic)
        agent.flow_loss(torch.zeros(4, 1))
        assert (len(target), len(online)) == ((1, 0) if which == "target" else (0, 1))


def test_loss_is_the_plain_sum_over_steps_and_the_terminal_gradient_is_capped():
    agent = toy_qam()
    s = torch.linspace(0.1, 3.0, 64).view(-1, 1)
    for critic in (agent.critic, agent.target_critic):  # grad_a Q = s: norms spread
        critic.forward = lambda s_, a: (s_[:, 0] * a[:, 0]).unsqueeze(0).expand(2, -1)
    out = {}
    for scale, clip in (("sum", "norm"), ("mean", "norm"), ("sum", "off")):
        agent.cfg = dataclasses.replace(agent.cfg, qam_loss_scale=scale, qam_adjoint_clip=clip)
        torch.manual_seed(5)
        out[scale, clip] = agent.flow_loss(s)
    n = agent.spec.flow_steps
    assert out["sum", "norm"][0].item() == pytest.approx(
        2 * n * out["mean", "norm"][0].item(), rel=1e-5
    )
    assert (
        out["sum", "norm"][1]["adjoint_norm_max"] < 0.95 * out["sum", "off"][1]["adjoint_norm_max"]
    )
