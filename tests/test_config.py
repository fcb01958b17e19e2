"""Presets, the paper's Table 2 lookup and command-line overrides."""

import pytest

from laser_train.config import Config, make_config, parse_override, table2


def test_table2_values():
    assert table2("cube-single-play-singletask-task2-v0") == (5, 0.5)
    assert table2("cube-single-noisy-singletask-task1-v0") == (1, 0.0)
    assert table2("scene-noisy-singletask-task5-v0") == (5, 0.5)
    assert table2("antmaze-large-explore-singletask-task3-v0") == (1, 0.5)
    with pytest.raises(ValueError):
        table2("humanoidmaze-medium-navigate-singletask-v0")


def test_paper_preset_is_table1():
    c = make_config("paper").resolved()
    assert (c.lr, c.batch_size, c.gamma, c.tau, c.max_grad_norm) == (3e-4, 256, 0.995, 0.005, 10.0)
    assert c.hidden_dims == (512, 512, 512, 512) and c.num_critics == 8 and c.flow_steps == 10
    assert (c.inv_alpha, c.sigma0_p) == (10.0, 0.999)
    # the authors' budget by task family (their README), not one 1M for every task
    assert c.steps == 2_000_000
    budget = {
        "cube-single-noisy-singletask-task1-v0": 1_000_000,
        "scene-play-singletask-task2-v0": 2_000_000,
        "cube-double-play-singletask-task2-v0": 2_000_000,
        "antmaze-large-navigate-singletask-task1-v0": 5_000_000,
        "antmaze-large-explore-singletask-task1-v0": 8_000_000,
    }
    for env, steps in budget.items():
        assert make_config("paper", env=env).resolved().steps == steps, env
    assert make_config("paper", steps=123).resolved().steps == 123  # an explicit budget wins


def test_resolved_fills_table2_but_keeps_explicit():
    c = make_config("cpu", env="cube-double-noisy-singletask-task1-v0").resolved()
    assert (c.horizon, c.rho) == (1, 0.0)
    c = make_config(
        "cpu", env="cube-double-noisy-singletask-task1-v0", horizon=3, rho=0.25
    ).resolved()
    assert (c.horizon, c.rho) == (3, 0.25)


def test_overrides_are_typed():
    assert parse_override(Config, "steps=12") == ("steps", 12)
    assert parse_override(Config, "tau=0.01") == ("tau", 0.01)
    assert parse_override(Config, "hidden_dims=[8,8]") == ("hidden_dims", (8, 8))
    with pytest.raises(ValueError, match="expects int"):
        parse_override(Config, "steps=ten")
    with pytest.raises(ValueError, match="unknown config field"):
        parse_override(Config, "nope=1")


def test_bad_choice_is_rejected():
    with pytest.raises(ValueError, match="reward_clip"):
        make_config("cpu", reward_clip="sometimes").resolved()


AMX_CPU = "flags : fpu sse avx2 avx512f avx512_bf16 amx_bf16 amx_tile"
AVX2_CPU = "flags : fpu sse avx2 fma"


def test_bf16_default_and_warning_follow_the_cpus_matrix_units():
    """bf16 is the default only with bf16 matrix units; asked for without them, one warning line
    (emulated bf16 matmuls ran 20-27x slower than fp32 on an AVX2-only CPU); fp32 never warns."""
    from laser_train.config import cpu_has_bf16_units, precision_warning

    assert cpu_has_bf16_units(AMX_CPU) and cpu_has_bf16_units("flags : avx512_bf16")
    assert not cpu_has_bf16_units(AVX2_CPU) and not cpu_has_bf16_units("flags : avx512f amx_tile")
    assert precision_warning("bf16", "cpu", AMX_CPU) is None
    w = precision_warning("bf16", "cpu", AVX2_CPU)
    assert w and w.startswith("warning: precision bf16") and "\n" not in w and "precision=auto" in w
    assert precision_warning("fp32", "cpu", AVX2_CPU) is None
    assert precision_warning("bf16", "cuda", AVX2_CPU) is None  # the GPU's own bf16 path
