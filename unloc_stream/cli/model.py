"""Print the UnLoc network's output shape at every stage of each stream, and its parameter counts,
for a dummy input of a preset's sizes (LiDAR scan, camera image, radar scan). With --checkpoint, the
network of that checkpoint, and what it was trained for: sensors, epochs, each sensor's held-out error
and the share it gets in the fused pose."""

from __future__ import annotations

import argparse
import json

from unloc_stream.errors import ConfigError, UnlocError

EXAMPLES = """examples:
  unloc model --preset small
  unloc model --preset paper --json > paper-shapes.json
  unloc model --preset small --points 5000
  unloc model --checkpoint model.pt          # its sensors, epochs, held-out errors, fusion weights
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """--preset or --checkpoint, --points, --json."""
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--preset", default="small", choices=["paper", "small"], help="model preset")
    which.add_argument("--checkpoint", default=None, metavar="CKPT",
                       help="describe this checkpoint's network and training instead of a preset")
    parser.add_argument("--points", type=int, default=20000, help="points in the dummy LiDAR scan")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _fmt_shape(rec: dict) -> str:
    shape = rec.get("shape")
    text = "x".join(map(str, shape)) if shape and not isinstance(shape[0], list) else str(shape)
    if "active_voxels" in rec:
        text += f"  ({rec['active_voxels']} active voxels)"
    return text


def run(args: argparse.Namespace) -> int:
    """Build the preset (or the checkpoint's network), run the dummy input, print the table or JSON."""
    from unloc_core.config import preset
    from unloc_core.summary import describe
    from unloc_stream.rig import default_sensors, paper_sensors

    if args.points < 1:
        raise ConfigError(f"--points must be positive, got {args.points}")
    trained = _checkpoint_info(args.checkpoint) if args.checkpoint else None
    try:
        if trained:
            built = trained.pop("built")
            info = describe(trained.pop("config"), args.points, built.sensor_set, built.camera_streams)
        else:  # a preset for the paper's six sensors
            paper = default_sensors().subset(paper_sensors())
            info = describe(preset(args.preset), args.points, paper)
    except ValueError as exc:
        raise UnlocError(str(exc)) from None
    if trained:
        info["checkpoint"] = trained
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    if trained:
        _print_checkpoint(args.checkpoint, trained)
    name = f"checkpoint {args.checkpoint}" if trained else f"preset {args.preset}"
    print(f"UnLoc {name}: dummy input LiDAR {args.points} points, image "
          f"{'x'.join(map(str, info['input']['image']))}, radar {'x'.join(map(str, info['input']['radar']))}")
    for stream, recs in info["streams"].items():
        print(f"\n{stream}")
        for rec in recs:
            print(f"  {rec['stage']:<24} {_fmt_shape(rec):<44} {rec['params']:>12,d} params")
    print("\nparameters")
    for name, n in info["params"].items():
        print(f"  {name:<24} {n:>12,d}")
    return 0


def _checkpoint_info(path: str) -> dict:
    """A checkpoint's config (a ModelConfig, under "config"), sensors, epochs and held-out errors."""
    from unloc_core.fusion import choose_fusion, held_out_errors
    from unloc_stream.rig import load_checkpoint

    try:
        ckpt = load_checkpoint(path)
        ckpt.build_model()  # the weights must fit the config, as they must for localize and score
    except (OSError, ValueError) as exc:
        raise UnlocError(str(exc).splitlines()[0]) from None
    found = held_out_errors(ckpt.meta)
    fusion = choose_fusion("auto", ckpt.meta, ckpt.sensors, path)
    return {"config": ckpt.config, "built": ckpt, "model_id": ckpt.model_id, "sensors": list(ckpt.sensors),
            "short_names": ckpt.sensor_set.labels(),
            "preset": ckpt.meta.get("preset"), "epochs": ckpt.meta.get("epochs"),
            "train_files": ckpt.meta.get("train_files", []), "val_files": ckpt.meta.get("val_files", []),
            "held_out": found[0] if found else {}, "held_out_source": found[1] if found else None,
            "fusion": fusion.describe(ckpt.sensors, ckpt.sensor_set.labels())}


def _print_checkpoint(path: str, info: dict) -> None:
    """What the checkpoint was trained for, before the shapes table."""
    print(f"checkpoint {path}: {info['model_id']}, preset {info['preset'] or 'custom'}, "
          f"{info['epochs'] if info['epochs'] is not None else '?'} epochs")
    print(f"  trained on {', '.join(info['train_files']) or '?'}"
          + (f"; validated on {', '.join(info['val_files'])}" if info["val_files"] else ""))
    if info["held_out"]:
        print(f"  held-out error ({info['held_out_source']}):")
        for s in info["sensors"]:
            e = info["held_out"].get(s)
            if e is not None:
                short = info["short_names"].get(s, s)
                print(f"    {short:<3} {s:<16} {e['t_mean_m']:9.3f} m {e['r_mean_deg']:8.3f} deg "
                      f"({int(e.get('count', 0))} samples)")
    else:
        print("  no held-out errors (trained without validation)")
    print(f"  fusion: {info['fusion']}\n")
