"""Networks (Table 1): Xavier-uniform weights, zero biases, GELU (tanh), LayerNorm in the critic
only, the batched critic ensemble equal to K independent MLPs, ``[s, x, t]`` inputs with raw
``t``."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from laser_train.networks import MLP, Critic, EnsembleMLP, VelocityField


def test_mlp_init_xavier_uniform_zero_bias_no_layernorm():
    torch.manual_seed(0)
    net = MLP(30, 7, [256, 256])
    for layer in [*net.hidden, net.out]:
        fan_out, fan_in = layer.weight.shape
        bound = math.sqrt(6 / (fan_in + fan_out))
        assert layer.weight.abs().max() <= bound
        assert layer.weight.std().item() == pytest.approx(
            bound / math.sqrt(3), rel=0.05
        )  # uniform(-b, b)
        assert torch.equal(layer.bias, torch.zeros_like(layer.bias))
    assert net.norms is None


def test_mlp_forward_is_gelu_tanh_between_layers():
    torch.manual_seed(0)
    net = MLP(4, 3, [8, 8])
    x = torch.randn(5, 4)
    h = x
    for layer in net.hidden:
        h = F.gelu(layer(h), approximate="tanh")
    assert torch.allclose(net(x), net.out(h), atol=1e-6)


def test_ensemble_equals_independent_members_with_layernorm():
    torch.manual_seed(0)
    k, din, dout, hidden = 4, 5, 1, [16, 16]
    ens = EnsembleMLP(k, din, dout, hidden, layer_norm=True)
    with torch.no_grad():  # non-trivial LayerNorm affine parameters per member
        for p in [*ens.ln_weights, *ens.ln_biases]:
            p.add_(0.3 * torch.randn_like(p))
    x = torch.randn(7, din)
    out = ens(x)
    assert out.shape == (k, 7, dout)
    for m in range(k):
        h = x
        for i in range(len(ens.weights)):
            h = h @ ens.weights[i][m] + ens.biases[i][m]
            if i < len(ens.weights) - 1:
                h = F.gelu(h, approximate="tanh")
                h = (
                    F.layer_norm(h, h.shape[-1:], eps=1e-6) * ens.ln_weights[i][m]
                    + ens.ln_biases[i][m]
                )
        assert torch.allclose(out[m], h, atol=1e-5)
    # members are initialised independently
    assert not torch.equal(ens.weights[0][0], ens.weights[0][1])
    assert all(torch.equal(b, torch.zeros_like(b)) for b in ens.biases)


def test_critic_shape_and_per_member_inputs():
    torch.manual_seed(0)
    critic = Critic(6, 4, [16, 16], num_members=8)
    s, a = torch.randn(10, 6), torch.randn(10, 4)
    q = critic(s, a)
    assert q.shape == (8, 10)
    assert torch.allclose(critic.ensemble(torch.cat([s, a], -1)).squeeze(-1), q)
    assert critic.ensemble.layer_norm


def test_velocity_field_concatenates_s_x_t_with_raw_t():
    torch.manual_seed(0)
    v = VelocityField(3, 2, [16])
    x, s = torch.randn(4, 3), torch.randn(4, 2)
    out = v(x, 0.3, s)
    assert torch.allclose(out, v.net(torch.cat([s, x, torch.full((4, 1), 0.3)], -1)))
    assert torch.allclose(out, v(x, torch.full((4,), 0.3), s)) and torch.allclose(
        out, v(x, torch.full((4, 1), 0.3), s)
    )
    base = VelocityField(3, 0, [16])
    assert torch.allclose(base(x, 0.7), base.net(torch.cat([x, torch.full((4, 1), 0.7)], -1)))
