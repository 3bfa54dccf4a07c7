"""Generate one drive through the synthetic town as an Oxford Radar RobotCar sequence folder.

Writes OUT/<YYYY-MM-DD-HH-MM-SS>-radar-oxford-10k/ with radar/, velodyne_left|right/, mono_left|right|rear/,
their .timestamps, gps/ins.csv (50 Hz), gps/gps.csv and vo/vo.csv, plus OUT/<name>.synth.json with the
parameters. The same seed and drive give the same bytes; different drives of one seed share the
town but not its parked cars, road works, light or timing.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tools.synth.drive import DriveSpec, generate
from tools.synth.route import ROUTE_NAMES
from unloc_stream.progress import Progress

EXAMPLES = """examples:
  python tools/synth/generate.py --out data --seed 1 --drive train-a --duration 30
  python tools/synth/generate.py --out data --seed 1 --drive test --duration 30 --route outer --start-m 15
  python tools/synth/generate.py --out data --seed 1 --drive big --duration 60 --image-size 512x512 \\
      --lidar-columns 1080 --lidar-format both
"""


def parse_size(text: str) -> tuple[int, int]:
    """'128' or '160x120' → (width, height)."""
    parts = text.lower().split("x")
    try:
        w, h = (int(parts[0]), int(parts[0])) if len(parts) == 1 else (int(parts[0]), int(parts[1]))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must be N or WxH, got {text!r}") from None
    return w, h


def build_parser() -> argparse.ArgumentParser:
    """The command line of the generator."""
    p = argparse.ArgumentParser(prog="generate.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EXAMPLES)
    p.add_argument("--out", type=Path, required=True, help="folder that receives the sequence folder")
    p.add_argument("--seed", type=int, default=1, help="town seed (default 1)")
    p.add_argument("--drive", required=True, help="drive name: picks its objects, light, timing, date")
    p.add_argument("--duration", type=float, required=True, help="seconds of sensor data")
    p.add_argument("--route", default="outer", choices=ROUTE_NAMES, help="loop to drive (default outer)")
    p.add_argument("--start-m", type=float, default=0.0, help="metres into the loop to start (default 0)")
    p.add_argument("--image-size", type=parse_size, default=(128, 128),
                   help="camera size N or WxH, even (default 128; the real monos are 1024)")
    p.add_argument("--lidar-columns", type=int, default=360,
                   help="firings per Velodyne sweep, a multiple of 12 (default 360; real ≈ 1080)")
    p.add_argument("--lidar-format", choices=("png", "bin", "both"), default="png",
                   help="raw PNG scans, planar .bin point clouds or both (default png)")
    p.add_argument("--start-time", type=int, default=None,
                   help="first INS time in µs since the epoch (default: a January 2019 day from the drive)")
    p.add_argument("--workers", type=int, default=2, help="render processes (default 2)")
    p.add_argument("--force", action="store_true", help="replace an existing sequence folder")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the generator; prints the sequence folder on stdout."""
    args = build_parser().parse_args(argv)
    spec = DriveSpec(seed=args.seed, drive=args.drive, duration_s=args.duration, route=args.route,
                     start_m=args.start_m, image_width=args.image_size[0], image_height=args.image_size[1],
                     lidar_columns=args.lidar_columns, lidar_format=args.lidar_format,
                     start_us=args.start_time)
    try:
        spec.validate()
    except ValueError as exc:
        print(f"generate.py: error: {exc}", file=sys.stderr)
        return 2
    from tools.synth.drive import schedule

    total = sum(len(v) for k, v in schedule(spec).items() if k in spec.sensors)
    started = time.monotonic()
    with Progress(f"synth {spec.drive}", total=total, enabled=not args.quiet) as progress:
        try:
            path = generate(spec, args.out, workers=args.workers, force=args.force, progress=progress)
        except (FileExistsError, ValueError) as exc:
            print(f"generate.py: error: {exc}", file=sys.stderr)
            return 2
    if not args.quiet:
        print(f"wrote {path} ({total} frames, {time.monotonic() - started:.1f} s)", file=sys.stderr)
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
