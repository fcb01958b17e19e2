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


# ------------------------------------------------------------------ each agent's settings beside it
def _settings_modules():
    from laser_train.config import AGENT_SETTINGS

    return AGENT_SETTINGS


def test_each_agents_settings_are_its_own_and_reach_the_flat_config():
    """An agent's settings class (agents/<agent>_config.py) declares its fields once: no field in
    two classes or in the trainer's own (a dataclass would silently merge them), each is a
    Config field with the same default, and its ranges and choices name only its own fields."""
    import dataclasses

    from laser_train.config import Config

    seen: dict[str, str] = {}
    trainer_own = set(Config.__dataclass_fields__) - {
        f.name for m in _settings_modules() for cls in _classes(m) for f in dataclasses.fields(cls)
    }
    for m in _settings_modules():
        (cls,) = _classes(m)
        names = {f.name for f in dataclasses.fields(cls)}
        for n in names:
            assert n not in seen, f"{n} in {m.__name__} and {seen[n]}"
            assert n not in trainer_own
            seen[n] = m.__name__
        assert set(m.RANGES) <= names and set(m.CHOICES) <= names and set(m.LEGACY) <= names
        assert m.get_config() == {n: getattr(Config(), n) for n in names}
    assert {"inv_alpha", "fql_alpha", "qam_tau", "reform_base"} <= set(seen)
    assert {"steps", "batch_size", "horizon", "rho"} <= trainer_own


def _classes(m):
    import dataclasses

    return [
        v for v in vars(m).values() if dataclasses.is_dataclass(v) and v.__module__ == m.__name__
    ]


def test_an_agent_module_shows_its_settings():
    """A reader of agents/laser.py finds LASER's hyperparameters: its get_config()."""
    from laser_train.agents import fql, laser, qam_e

    assert laser.get_config()["inv_alpha"] == 10.0 and laser.get_config()["sigma0_p"] == 0.999
    assert fql.get_config() == {"fql_alpha": 0.0}
    assert set(qam_e.get_config()) == {
        "qame_sigma_a",
        "qame_target_entropy",
        "qame_entropy_per_dim",
    }


@pytest.mark.parametrize(
    "agent, env, field, value",
    [
        ("fql", "cube-single-play-singletask-task2-v0", "fql_alpha", 300.0),
        ("fql", "antmaze-large-explore-navigate-v0", "fql_alpha", 0.3),
        ("dsrl", "scene-play-singletask-task2-v0", "dsrl_sigma_z", 0.75),
        ("qam", "antmaze-large-navigate-v0", "qam_tau", 10.0),
        ("qam-e", "cube-single-noisy-singletask-task1-v0", "qam_tau", 3.0),
        ("qam-e", "cube-single-noisy-singletask-task1-v0", "qame_sigma_a", 0.5),
        ("qam-e", "", "qame_sigma_a", 0.01),  # no simulator: cube-single-play's column
    ],
)
def test_table3_columns_beside_their_agents_resolve_by_task(agent, env, field, value):
    c = make_config("cpu", agent=agent, env=env, precision="fp32").resolved()
    assert getattr(c, field) == value


def test_a_shipped_policy_and_kept_runs_configs_still_load():
    """Configs written before the settings moved beside their agents (the shipped policy's,
    the kept runs' config.json) load and resolve to what they recorded."""
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    shipped = json.loads(
        (root / "laser_ros/policies/cube-single-play-task2/policy.json").read_text()
    )
    docs = [shipped["metadata"]["config"]]
    docs += [json.loads(p.read_text()) for p in sorted(root.glob("kept_runs/*/config.json"))]
    assert len(docs) >= 3
    from laser_train.config import upgrade_config_dict

    for d in map(upgrade_config_dict, docs):  # a legacy variant name means the same run
        c = Config.from_json(d).resolved()
        for k in ("agent", "inv_alpha", "horizon", "rho", "hidden_dims", "variant"):
            if k in d:
                got = list(getattr(c, k)) if k == "hidden_dims" else getattr(c, k)
                assert got == d[k], k
