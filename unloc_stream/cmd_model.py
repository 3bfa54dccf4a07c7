"""Print the UnLoc network's output shape at every stage of each stream, and its parameter counts,
for a dummy input of a preset's sizes (LiDAR scan, camera image, radar scan)."""

from __future__ import annotations

import argparse
import json

from unloc_stream.errors import UnlocError

EXAMPLES = """examples:
  unloc model --preset small
  unloc model --preset paper --json > paper-shapes.json
  unloc model --preset small --points 5000
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """--preset, --points, --json."""
    parser.add_argument("--preset", default="small", choices=["paper", "small"], help="model preset")
    parser.add_argument("--points", type=int, default=20000, help="points in the dummy LiDAR scan")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _fmt_shape(rec: dict) -> str:
    shape = rec.get("shape")
    text = "x".join(map(str, shape)) if shape and not isinstance(shape[0], list) else str(shape)
    if "active_voxels" in rec:
        text += f"  ({rec['active_voxels']} active voxels)"
    return text


def run(args: argparse.Namespace) -> int:
    """Build the preset, run the dummy input, print the table or JSON."""
    from unloc_core.config import preset
    from unloc_core.summary import describe

    if args.points < 1:
        raise UnlocError(f"--points must be positive, got {args.points}")
    try:
        info = describe(preset(args.preset), points=args.points)
    except ValueError as exc:
        raise UnlocError(str(exc)) from None
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"UnLoc preset {args.preset}: dummy input LiDAR {args.points} points, image "
          f"{'x'.join(map(str, info['input']['image']))}, radar {'x'.join(map(str, info['input']['radar']))}")
    for stream, recs in info["streams"].items():
        print(f"\n{stream}")
        for rec in recs:
            print(f"  {rec['stage']:<24} {_fmt_shape(rec):<44} {rec['params']:>12,d} params")
    print("\nparameters")
    for name, n in info["params"].items():
        print(f"  {name:<24} {n:>12,d}")
    return 0
