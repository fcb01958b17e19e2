"""The two LASERs, point by point (docs/algorithm.md, "Paper text and the authors' code").

Each test sets one field to each of its two values and checks the behaviour that tells them
apart, so a test fails if a field is wired to the other behaviour (or not wired at all)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from laser_train.agents.laser import LaserAgent, adjoint_matching_loss
from laser_train.agents.critic import chunked_td_loss
from laser_train.batches import ChunkSampler
from laser_train.config import VARIANT_FIELDS, Config, make_config
from laser_train.flows import project_to_ball

pytestmark = [pytest.mark.train]

GAMMA = 0.995


def agent(obs_dim=3, action_dim=2, horizon=2, **cfg) -> LaserAgent:
    c = make_config(
        "cpu", agent="laser", horizon=horizon, rho=0.5, hidden_dims=(32, 32), num_critics=4, **cfg
    ).resolved()
    torch.manual_seed(0)
    return LaserAgent(c, obs_dim, action_dim)


def with_fields(a: LaserAgent, **fields) -> LaserAgent:
    a.cfg = dataclasses.replace(a.cfg, **fields)
    return a


# -- the switch ------------------------------------------------------------------------------------


def test_a_variant_sets_every_field_and_set_overrides_one():
    for variant, fields in VARIANT_FIELDS.items():
        c = make_config("cpu", variant=variant).resolved()
        assert {k: getattr(c, k) for k in fields} == fields
    c = make_config("cpu", variant="authors", adjoint_critic="online").resolved()
    assert c.adjoint_critic == "online" and c.adjoint_scale == "mean-norm"
    with pytest.raises(ValueError, match="adjoint_scale"):
        make_config("cpu", adjoint_scale="mean").resolved()


def test_a_config_saved_when_variant_named_the_extraction_resumes_as_paper_text():
    saved = make_config("cpu").to_json()
    saved.update(variant="bptt")
    for k in VARIANT_FIELDS["paper-text"]:
        saved.pop(k)
    c = Config.from_json(saved).resolved()
    assert (c.variant, c.extraction) == ("paper-text", "bptt")
    assert c.grad_clip == "global" and c.chunk_targets == "to-success"


# -- 1. terminal adjoint scale ---------------------------------------------------------------------


@pytest.mark.parametrize("q_scale", [1e-3, 1.0, 1e3])
def test_mean_norm_adjoint_has_mean_norm_inv_alpha_whatever_the_critic_scale(q_scale):
    a = with_fields(agent(), adjoint_scale="mean-norm", reward_clip="norm")
    torch.manual_seed(1)
    s, w = torch.randn(64, 3), torch.randn(64, 4) * 0.3
    u = torch.randn(64, 4)
    q = lambda w_, s_: (q_scale * (w_ * u).sum(-1), torch.zeros(len(w_), dtype=torch.bool))  # noqa: E731
    g, _ = a.terminal_adjoint(w, s, q)
    assert g.norm(dim=-1).mean().item() == pytest.approx(a.cfg.inv_alpha, rel=1e-5)
    # paper text: the adjoint scales with the critic (here every row has the same norm: no clipping)
    a.cfg = dataclasses.replace(a.cfg, adjoint_scale="alpha", reward_clip="off")
    g, _ = a.terminal_adjoint(w, s, q)
    torch.testing.assert_close(g, -q_scale * u * a.cfg.inv_alpha)


# -- 2. which critic the adjoint differentiates ----------------------------------------------------


def test_the_adjoint_moves_with_the_target_critic_not_the_online_one():
    a = with_fields(agent(), adjoint_scale="alpha", reward_clip="off", adjoint_critic="target")
    torch.manual_seed(2)
    s, w = torch.randn(16, 3), torch.randn(16, 4) * 0.3
    g0, _ = a.terminal_adjoint(w, s)
    with torch.no_grad():
        for p in a.critic.parameters():
            p.add_(torch.randn_like(p))
    torch.testing.assert_close(a.terminal_adjoint(w, s)[0], g0)  # online changed: same
    with torch.no_grad():
        for p in a.target_critic.parameters():
            p.add_(torch.randn_like(p))
    assert not torch.allclose(a.terminal_adjoint(w, s)[0], g0)  # target changed: moves
    a.cfg = dataclasses.replace(a.cfg, adjoint_critic="online")
    g_online, _ = a.terminal_adjoint(w, s)
    with torch.no_grad():
        for p in a.critic.parameters():
            p.add_(torch.randn_like(p))
    assert not torch.allclose(a.terminal_adjoint(w, s)[0], g_online)


# -- 3. where the gradient is taken ----------------------------------------------------------------


def test_projected_mode_takes_the_gradient_at_the_projected_latent():
    a = with_fields(agent(), adjoint_scale="alpha", reward_clip="off")
    r = a.spec.ball_radius
    torch.manual_seed(3)
    s = torch.randn(32, 3)
    w = torch.randn(32, 4)
    w = w / w.norm(dim=-1, keepdim=True) * r * 2.0  # every row outside the ball
    u = torch.randn(32, 4)
    # Q(z) = u.z + |z|^2 / 2, gradient u + z
    q_of_z = lambda z: (z * u).sum(-1) + 0.5 * z.pow(2).sum(-1)  # noqa: E731
    through = lambda w_, s_: (q_of_z(project_to_ball(w_, r)[0]), project_to_ball(w_, r)[1])  # noqa: E731
    at_z = lambda z, s_: (q_of_z(z), torch.zeros(len(z), dtype=torch.bool))  # noqa: E731

    a.cfg = dataclasses.replace(a.cfg, adjoint_at="projected")
    g, info = a.terminal_adjoint(w, s, at_z)
    z = project_to_ball(w, r)[0]
    torch.testing.assert_close(g, -(u + z) * a.cfg.inv_alpha)
    assert info["projected_fraction_am"] == 1.0

    a.cfg = dataclasses.replace(a.cfg, adjoint_at="through-projection")
    g, _ = a.terminal_adjoint(w, s, through)
    radial = (g * w).sum(-1) / w.norm(dim=-1)
    assert radial.abs().max() < 1e-4  # only the tangential part survives
    assert g.norm(dim=-1).min() > 1e-2


# -- 4. adjoint-matching loss scale ----------------------------------------------------------------


def test_am_loss_sum_is_2n_times_the_paper_texts_mean():
    torch.manual_seed(4)
    n, b, d = 10, 8, 4
    v_pol, v_base, gs = torch.randn(n, b, d), torch.randn(n, b, d), torch.randn(n, b, d)
    sig = torch.rand(n) + 0.5
    mean = adjoint_matching_loss(v_pol, v_base, gs, sig, "mean")
    total = adjoint_matching_loss(v_pol, v_base, gs, sig, "sum")
    assert total.item() == pytest.approx(2 * n * mean.item(), rel=1e-6)
    by_hand = (
        ((2 / sig.view(n, 1, 1)) * (v_pol - v_base) + sig.view(n, 1, 1) * gs)
        .pow(2)
        .sum(-1)
        .sum(0)
        .mean()
    )
    assert total.item() == pytest.approx(by_hand.item(), rel=1e-6)


# -- 5. gradient clipping groups -------------------------------------------------------------------


def _huge_losses(a: LaserAgent) -> dict[str, torch.Tensor]:
    s = torch.randn(32, 3)
    pol = a.policy.latent_policy(torch.randn(32, 4), torch.rand(32, 1), s)
    crit = a.critic(s, torch.randn(32, 4))
    return {"latent_policy": 1e4 * pol.pow(2).mean(), "critic": 1e4 * crit.pow(2).mean()}


def _group_norms(a: LaserAgent) -> tuple[float, float]:
    def norm(module):
        return torch.sqrt(
            sum(p.grad.pow(2).sum() for p in module.parameters() if p.grad is not None)
        ).item()

    return norm(a.policy.latent_policy), norm(a.critic)


def test_policy_vs_rest_clips_each_group_within_its_own_bound():
    a = with_fields(agent(), grad_clip="policy-vs-rest")
    m = a.optimize(_huge_losses(a))
    pol, rest = _group_norms(a)
    bound = a.cfg.max_grad_norm
    assert pol == pytest.approx(bound, rel=1e-4) and rest == pytest.approx(bound, rel=1e-4)
    assert m["clipped/latent_policy"] == 1.0 and m["clipped/rest"] == 1.0
    assert m["grad_norm/latent_policy"] > bound and m["grad_norm/rest"] > bound
    # one global norm: the two together are within the bound
    b = with_fields(agent(), grad_clip="global")
    b.optimize(_huge_losses(b))
    pol, rest = _group_norms(b)
    assert (pol**2 + rest**2) ** 0.5 == pytest.approx(bound, rel=1e-4)


# -- 6. non-finite gradients -----------------------------------------------------------------------


def test_a_non_finite_group_is_zeroed_and_counted_the_other_group_steps():
    a = with_fields(agent(), grad_clip="policy-vs-rest", nonfinite_grads="zero")
    losses = _huge_losses(a)
    losses["critic"] = losses["critic"] * float("nan")
    before_critic = [p.detach().clone() for p in a.critic.parameters()]
    before_pol = [p.detach().clone() for p in a.policy.latent_policy.parameters()]
    m = a.optimize(losses)
    assert m["nonfinite/rest"] == 1.0 and m["nonfinite/latent_policy"] == 0.0
    # a fresh Adam with a zero gradient does not move; the critic stays as it was, finite
    for p, q in zip(a.critic.parameters(), before_critic):
        assert torch.equal(p, q)
    moved = any(
        not torch.equal(p, q) for p, q in zip(a.policy.latent_policy.parameters(), before_pol)
    )
    assert moved and all(torch.isfinite(p).all() for p in a.parameters())
    # paper text: nothing is zeroed; the non-finite norm is reported (the trainer stops the run)
    b = with_fields(agent(), grad_clip="policy-vs-rest", nonfinite_grads="abort")
    losses = _huge_losses(b)
    losses["critic"] = losses["critic"] * float("nan")
    m = b.optimize(losses)
    assert not torch.isfinite(m["grad_norm/rest"]) and "nonfinite/rest" not in m


# -- 7. chunk batches ------------------------------------------------------------------------------


def episodes():
    """Two episodes: t 0..4 (ends by time limit) and t 5..9 with a success at t = 6."""
    n = 10
    t = np.arange(n, dtype=np.float32)
    return {
        'observations': np.stack([t, -t], axis=1),
        'next_observations': np.stack([t + 100, -t - 100], axis=1),
        'actions': np.stack([t / 10, -t / 10], axis=1),
        'rewards': np.array([1, 2, 3, 4, 5, 10, 20, 30, 40, 50], dtype=np.float32),
        'masks': np.array([1, 1, 1, 1, 1, 1, 0, 1, 1, 1], dtype=np.float32),
        'terminals': np.array([0, 0, 0, 0, 1, 0, 0, 0, 0, 1], dtype=np.float32),
    }


def test_whole_chunk_targets_weigh_a_chunk_across_an_episode_end_zero():
    h = 3
    whole = ChunkSampler(episodes(), h, GAMMA, seed=0, targets="whole-chunk").gather(
        np.array([3, 5, 1])
    )
    paper = ChunkSampler(episodes(), h, GAMMA, seed=0, targets="to-success").gather(
        np.array([3, 5, 1])
    )
    # t = 3 crosses the end of episode 1 (t 3, 4 | 5): weight 0 everywhere in the authors' batches
    assert whole['weight'][0] == 0.0 and not whole['valid'][0].any()
    assert paper['weight'][0] == 1.0 and paper['valid'][0].tolist() == [1, 1, 0]
    # its return and bootstrap: paper text truncates exactly (gamma^2), authors always gamma^h
    assert paper['discounts'][0] == pytest.approx(GAMMA**2)
    assert whole['discounts'][0] == pytest.approx(GAMMA**h)
    # t = 5 reaches the success at t = 6: paper text stops the return there, authors go on to the
    # chunk's end, with mask = min over the chunk = 0
    assert paper['rewards'][1] == pytest.approx(10 + GAMMA * 20)
    assert whole['rewards'][1] == pytest.approx(10 + GAMMA * 20 + GAMMA**2 * 30)
    assert paper['discounts'][1] == 0.0 and whole['discounts'][1] == 0.0
    assert whole['weight'][1] == 1.0 and whole['valid'][1].all()
    # a chunk inside one episode without success: the two agree
    for k in ('rewards', 'discounts', 'weight', 'valid'):
        np.testing.assert_allclose(whole[k][2], paper[k][2])


def test_the_critic_loss_ignores_weight_zero_chunks():
    a = agent(horizon=3)
    torch.manual_seed(5)
    b = 8
    batch = {
        "observations": torch.randn(b, 3),
        "next_observations": torch.randn(b, 3),
        "actions": torch.randn(b, 3, 2),
        "rewards": torch.randn(b),
        "discounts": torch.rand(b),
    }
    a_next = torch.randn(b, 6)
    full, _ = chunked_td_loss(
        a.critic, a.target_critic, {**batch, "weight": torch.ones(b)}, a_next, 0.5
    )
    half = torch.tensor([1.0] * 4 + [0.0] * 4)
    masked, _ = chunked_td_loss(a.critic, a.target_critic, {**batch, "weight": half}, a_next, 0.5)
    first, _ = chunked_td_loss(
        a.critic, a.target_critic, {k: v[:4] for k, v in batch.items()}, a_next[:4], 0.5
    )
    assert masked.item() == pytest.approx(first.item() / 2, rel=1e-5)  # a mean over the whole batch
    assert masked.item() < full.item()


@pytest.mark.parametrize("extraction", ["adjoint", "bptt", "no-entropy"])
def test_authors_update_runs_and_reports_its_clip_groups(extraction):
    """The paper's ablations run on the authors' variant too (its batches, clipping, guard)."""
    a = agent(obs_dim=2, horizon=2, variant="authors", extraction=extraction)
    sampler = ChunkSampler(episodes(), 2, GAMMA, seed=0, targets=a.cfg.chunk_targets)
    m = a.update(sampler.sample(16))
    assert {
        "clipped/latent_policy",
        "clipped/rest",
        "nonfinite/latent_policy",
        "nonfinite/rest",
    } <= set(m)
    assert all(torch.isfinite(v) for v in m.values())
