"""Outputs that would destroy their own input are refused before anything is written.

A command that writes a folder from another one (``laser-train package`` a policy from a run,
``laser-bag recover`` a bag from a damaged one) replaces its ``--out`` only when asked to; asked
to, it must still never replace (or write into) the very thing it reads: ``--out`` equal to the
source, or a folder that contains it, would delete the run or the recording with ``--replace`` /
``--overwrite``.
"""

from __future__ import annotations

from pathlib import Path


def refuse_output_over_source(
    source: str | Path, out: str | Path, what: str, *, inside_ok: bool = False
) -> None:
    """ValueError (one line) when ``out`` is ``source``, contains it, or (unless ``inside_ok``)
    lies inside it; ``what`` names the source in the message ("the run", "the bag")."""
    src, dst = Path(source).resolve(), Path(out).resolve()
    if dst == src:
        raise ValueError(f"--out {out} is {what} it is made from: choose another folder")
    if src.is_relative_to(dst):
        raise ValueError(
            f"--out {out} contains {what} it is made from ({source}): choose another folder"
        )
    if not inside_ok and dst.is_relative_to(src):
        raise ValueError(
            f"--out {out} lies inside {what} it is made from ({source}), which is never "
            "changed: choose a folder beside it"
        )
