"""``laser-bag``: ``info`` (topics, counts, duration, damage; works on a cut bag) and
``recover``."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from sim_bridge.bag.reader import bag_info
from sim_bridge.bag.recover import recover


def _state(info: dict[str, Any]) -> str:
    """One-line diagnosis: complete, DAMAGED (which chunks; footer and index or not), or
    TRUNCATED (no footer)."""
    dmg = info.get("damaged_chunks") or []
    if dmg:
        nums = ", ".join(f"{d['file']} chunk {c}" for d in dmg for c in d["chunks"]) or "records"
        tail = (
            "footer and index intact"
            if info["complete"] and all(i == "intact" for i in info.get("index", []))
            else "footer intact, index not"
            if info["complete"]
            else "no footer"
        )
        lost = info.get("lost_messages", 0)
        keeps = f"`laser-bag recover` keeps their {info['message_count']} messages" + (
            f"; {lost} more lost their channel definitions" if lost else ""
        )
        return (
            f"DAMAGED ({len(dmg)} damaged region(s) skipped: {nums}; {tail}; every intact "
            f"chunk read; {keeps})"
        )
    if info["complete"]:
        return "complete"
    return "TRUNCATED (no footer; run `laser-bag recover`)"


def _print_info(info: dict[str, Any]) -> None:
    print(f"bag:        {info['bag']}")
    for f in info["files"]:
        print(f"file:       {f}")
    print(f"state:      {_state(info)}")
    print(
        "metadata:   "
        f"{'metadata.yaml present' if info['has_metadata_yaml'] else 'no metadata.yaml'}"
    )
    print(f"duration:   {info['duration_s']:.3f} s")
    print(f"messages:   {info['message_count']}")
    w = max([len(t) for t in info["topics"]] + [5])
    for t, d in sorted(info["topics"].items()):
        print(f"  {t:<{w}}  {d['count']:>9}  {d['type']}")
    for e in info["errors"]:
        print(f"warning: {e}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="laser-bag", description="rosbag2 MCAP bag tools")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_info = sub.add_parser("info", help="topics, counts, duration; works on truncated bags")
    p_info.add_argument("bag")
    p_info.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p_rec = sub.add_parser("recover", help="rewrite a truncated bag into a valid indexed bag")
    p_rec.add_argument("bag")
    p_rec.add_argument("--out", default=None, help="output bag directory (default BAG_recovered)")
    p_rec.add_argument("--overwrite", action="store_true")
    p_rec.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "info":
            info = bag_info(args.bag)
            if args.json:
                json.dump(info, sys.stdout, indent=2)
                print()
            else:
                _print_info(info)
            return 0
        rep = recover(args.bag, args.out, overwrite=args.overwrite)
        if args.json:
            json.dump(rep.to_dict(), sys.stdout, indent=2)
            print()
        else:
            print(rep)
        return 0
    except (OSError, ValueError) as exc:  # a missing bag, an existing --out, a full disk, ...
        print(f"laser-bag: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
