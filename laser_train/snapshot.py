"""``laser-train snapshot``: the smallest copy of a run that ``--resume`` continues exactly.

A run directory holds every kept checkpoint, TensorBoard events and plots; to carry a long run
to another machine or sitting (or keep it in version control, where a fresh checkout loses
``runs/``) only this is needed::

    config.json                          the run's config
    train_metrics.csv, eval_metrics.csv  the logs up to the snapshot's step
    checkpoints/latest                   names the one checkpoint below
    checkpoints/step_NNNNNNNN/           the run's latest checkpoint, byte for byte (verified first)
    SNAPSHOT.json                        step, source, dataset sha256, and how to continue

``laser-train train --out SNAPSHOT_DIR --resume`` continues it bit for bit as the source run
would (``tests/test_trainer.py::test_a_snapshot_resumes_exactly_like_its_run``), and refuses a
dataset file other than the one the run trained on (the sha256 the checkpoint records). The
folder is assembled under a temporary name and renamed into place; an existing one is replaced
only with ``--replace``, after the new one is complete.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

LOGS = ("train_metrics.csv", "eval_metrics.csv")


def snapshot(run_dir: str | Path, out: str | Path, *, replace: bool = False) -> dict:
    """Write the resumable minimum of ``run_dir`` (its latest checkpoint) to ``out``;
    returns SNAPSHOT.json's content."""
    from .checkpoint import checkpoint_to_resume, read_train_spec
    from .package import install_folder
    from .policy import load_policy
    from .trainer import trim_log

    run_dir, out = Path(run_dir), Path(out)
    if out.resolve() == run_dir.resolve():
        raise ValueError(f"--out {out} is the run itself")
    if out.exists() and not replace:
        raise FileExistsError(
            f"{out} exists; pass --replace to replace it (the new snapshot is complete before the "
            "old goes)"
        )
    ckpt = checkpoint_to_resume(run_dir)
    doc = read_train_spec(ckpt)  # verifies SHA256SUMS over the training state
    load_policy(ckpt)  # and the policy files
    step = int(doc["step"])
    meta = doc.get("metadata", {})
    if (run_dir / "config.json").is_file():
        config = json.loads((run_dir / "config.json").read_text())
    else:
        config = doc["config"]

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.new-"))
    try:
        config["out"] = str(out)  # the path a resume of the snapshot writes to
        (tmp / "config.json").write_text(json.dumps(config, indent=2))
        # the logs without rows past the step (a resume would drop them) or cut short
        rows = {
            name: trim_log(run_dir / name, tmp / name, step)[1] if (run_dir / name).is_file() else 0
            for name in LOGS
        }
        (tmp / "checkpoints").mkdir()
        shutil.copytree(ckpt, tmp / "checkpoints" / ckpt.name)
        (tmp / "checkpoints" / "latest").write_text(ckpt.name)
        info = {
            "step": step,
            "steps_declared": int(doc["config"].get("steps", 0)),
            "source_run": str(run_dir),
            "checkpoint": ckpt.name,
            "git_commit": meta.get("git_commit"),
            "dataset": doc["config"].get("dataset"),
            "dataset_sha256": meta.get("dataset_sha256"),
            "train_seconds_total": meta.get("train_seconds_total"),
            "log_rows": rows,
            "continue": f"laser-train train --out {out} --resume",
        }
        (tmp / "SNAPSHOT.json").write_text(json.dumps(info, indent=2) + "\n")
        read_train_spec(
            tmp / "checkpoints" / ckpt.name
        )  # the copy, checked as a resume will check it
        install_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return info


def add_parser(sub) -> None:
    p = sub.add_parser(
        "snapshot",
        help="a run's latest checkpoint and logs -> a small folder that --resume continues",
    )
    p.add_argument("run_dir")
    p.add_argument("--out", required=True, help="the folder to write (itself a run directory)")
    p.add_argument(
        "--replace",
        action="store_true",
        help="replace an existing snapshot (after the new one is complete)",
    )
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    print(json.dumps(snapshot(args.run_dir, args.out, replace=args.replace), indent=2))
    return 0
