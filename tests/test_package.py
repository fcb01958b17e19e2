"""`laser-train package`: a run's final checkpoint becomes a policy folder that loads, is byte for
byte the checkpoint, says how to reproduce it, and is never silently replaced."""

import json
import shlex

import pytest

from laser_train.cli import build_parser, main as train_cli
from laser_train.config import Config, make_config
from laser_train.package import train_command
from laser_train.policy import load_policy, verify_checksums

from support.trainer_support import make_tiny_dataset, train_args

pytestmark = [pytest.mark.train]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("pkg")
    data = make_tiny_dataset(root / "data")
    out = root / "run"
    assert (
        train_cli(
            train_args(
                data,
                out,
                40,
                extra=["--set", "save_every=20", "--eval-every", "20", "--eval-episodes", "1"],
            )
        )
        == 0
    )
    return out


def _files(d):
    return {p.name: p.read_bytes() for p in d.iterdir()}


def test_package_writes_the_final_checkpoint_with_its_provenance(run, tmp_path):
    out = tmp_path / "policies" / "tiny"
    assert train_cli(["package", str(run), "--out", str(out), "--compare", f"again={run}"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "PROVENANCE.md",
        "SHA256SUMS",
        "eval_metrics.csv",
        "learning_curve.png",
        "policy.json",
        "policy.safetensors",
    ]
    ckpt = run / "checkpoints" / "step_00000040"  # the latest, not a chosen one
    for name in ("policy.safetensors", "policy.json"):
        assert (out / name).read_bytes() == (ckpt / name).read_bytes()
    assert verify_checksums(out)
    listed = {line.split()[1] for line in (out / "SHA256SUMS").read_text().splitlines()}
    assert listed == {p.name for p in out.iterdir()} - {"SHA256SUMS"}
    assert load_policy(out)[1]["step"] == 40
    assert not (out / "train_state.safetensors").exists()
    assert (out / "learning_curve.png").stat().st_size > 1000
    assert (
        len((out / "eval_metrics.csv").read_text().splitlines()) == 1 + 2
    )  # evaluations at 20 and 40
    text = (out / "PROVENANCE.md").read_text()
    assert (
        "Step **40**" in text
        and "checkpoints/latest named" in text
        and "evaluation at this step" in text
    )
    assert "| 20 |" in text and "| 40 |" in text and "sha256" in text and "again" in text


def test_the_provenance_command_rebuilds_the_runs_config(run):
    """Parsed by the real CLI parser, the written command gives back the run's config."""
    saved = json.loads((run / "config.json").read_text())
    cmd = train_command(saved)
    args = build_parser().parse_args(shlex.split(cmd)[1:])
    named = {
        k: getattr(args, k)
        for k in (
            "agent",
            "variant",
            "extraction",
            "env",
            "dataset",
            "steps",
            "eval_episodes",
            "eval_every",
            "seed",
            "out",
        )
        if getattr(args, k) is not None
    }
    from laser_train.config import parse_override

    cfg = make_config(
        args.preset, **named, **dict(parse_override(Config, s) for s in args.set)
    ).resolved()
    assert cfg.to_json() == Config.from_json(saved).resolved().to_json()
    assert (
        "--set hidden_dims=16,16" in cmd and "--set precision=" in cmd
    )  # machine-dependent default: explicit


def test_an_existing_folder_is_replaced_only_when_asked(run, tmp_path):
    out = tmp_path / "p"
    assert train_cli(["package", str(run), "--out", str(out)]) == 0
    before = _files(out)
    assert (
        train_cli(["package", str(run), "--out", str(out), "--step", "20"]) == 2
    )  # refused, untouched
    assert _files(out) == before
    assert train_cli(["package", str(run), "--out", str(out), "--step", "20", "--replace"]) == 0
    assert load_policy(out)[1]["step"] == 20
    assert len((out / "eval_metrics.csv").read_text().splitlines()) == 1 + 1  # nothing past step 20
    assert "| 40 |" not in (out / "PROVENANCE.md").read_text().split("## Checkpoints")[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]  # no temporary or old folder left
    assert (
        train_cli(["package", str(run), "--out", str(tmp_path / "q"), "--step", "30"]) == 2
    )  # no such step
    assert (
        train_cli(["package", str(run), "--out", str(tmp_path / "q"), "--compare", f"x={tmp_path}"])
        == 2
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p"]


def test_a_corrupt_checkpoint_is_refused_and_nothing_is_written(run, tmp_path):
    import shutil

    bad = tmp_path / "run"
    shutil.copytree(run, bad)
    w = bad / "checkpoints" / "step_00000040" / "policy.safetensors"
    raw = bytearray(w.read_bytes())
    raw[-3] ^= 0xFF
    w.write_bytes(bytes(raw))
    out = tmp_path / "policies" / "x"
    assert train_cli(["package", str(bad), "--out", str(out)]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]  # no folder, no temporary


@pytest.mark.parametrize("where", ["run", "parent"])
def test_replace_never_replaces_the_run_it_packages(run, capsys, where):
    """`laser-train package RUN --out RUN --replace` (or the folder of all runs) would have
    swapped the run, checkpoints and all, for a policy folder."""
    out = run if where == "run" else run.parent
    before = sorted(str(p.relative_to(run)) for p in run.rglob("*"))
    assert train_cli(["package", str(run), "--out", str(out), "--replace"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert len(err) == 1 and "the run it is made from" in err[0], err
    assert sorted(str(p.relative_to(run)) for p in run.rglob("*")) == before
