"""Accuracy benchmark: a fixed synthetic town, several train drives, a held-out test drive, the small
preset trained for a fixed number of epochs on CPU, and the paper's Table II layout.

The drives all follow the town's outer loop on different days (other parked cars, road works,
light, speed, lane position, sensor timing); the test drive starts inside the stretch the train
drives cover, so it overlaps them in place but not in time. A validation drive (one more day) gives
each sensor's held-out error, which the fusion weights by (unloc_core.fusion); the equal mean of
DESIGN.md is scored beside it. Every step is cached under --out.
Goals reported against: all-sensor fusion better than every single sensor, and a mean error of at
most 1.0 m / 0.5° (the paper: 1.40 m / 0.48° on real Oxford data with all sensors).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tools.demo import CPU_TRAIN_RECIPE, DemoError, Runner  # noqa: E402
from tools.synth.drive import DriveSpec  # noqa: E402

EXAMPLES = """examples:
  python tools/bench/accuracy.py --out bench_out/accuracy
  python tools/bench/accuracy.py --out bench_out/accuracy --epochs 20 --train-drives 6
  python tools/bench/accuracy.py --out bench_out/accuracy_s1 --train-seed 1   # another training run
  python tools/bench/accuracy.py --out /tmp/acc_quick --train-drives 2 --train-duration 20 \\
      --test-duration 15 --epochs 2
"""

TABLE_II = ("L1", "L2", "C1", "R", "L1+C1+R", "L2+C2+R", "L1+L2+R", "all")
# Every single sensor: Table II shows C1 only (the paper's cameras were alike); with a stream per camera
# (the small preset) C2 and C3 differ from C1, so the goal is checked against all six.
SINGLES = ("L1", "L2", "C1", "C2", "C3", "R")
GOAL_T_M, GOAL_R_DEG = 1.0, 0.5


def drives(args: argparse.Namespace) -> tuple[list[DriveSpec], DriveSpec, DriveSpec]:
    """The benchmark's fixed train drives, its validation drive and its held-out test drive."""
    common = {"seed": args.seed, "image_width": args.image_size, "image_height": args.image_size,
              "lidar_columns": args.lidar_columns, "route": "outer"}
    train = [DriveSpec(drive=f"accuracy-train-{k + 1}", duration_s=args.train_duration, start_m=0.0,
                       **common) for k in range(args.train_drives)]
    val = DriveSpec(drive="accuracy-val", duration_s=args.val_duration, start_m=0.0, **common)
    test = DriveSpec(drive="accuracy-test", duration_s=args.test_duration, start_m=args.test_start_m,
                     **common)
    return train, val, test


def table(report: dict, title: str, names: tuple[str, ...] = TABLE_II, label: str = "combination") -> str:
    """One row per combination in `names` (default the Table II layout): mean and median errors."""
    lines = [title, f"{label:12s} {'samples':>7s} {'mean t (m)':>10s} {'median t':>9s} "
             f"{'mean r (°)':>10s} {'median r':>9s}"]
    combos = report["combinations"]
    for name in names:
        if name not in combos:
            continue
        c = combos[name]
        lines.append(f"{name:12s} {c['count']:7d} {c['translation_m']['mean']:10.3f} "
                     f"{c['translation_m']['median']:9.3f} {c['rotation_deg']['mean']:10.3f} "
                     f"{c['rotation_deg']['median']:9.3f}")
    return "\n".join(lines)


def goals(report: dict, singles_report: dict) -> list[tuple[str, bool, str]]:
    """The benchmark's goals: (name, met, measured); the singles come from the per-sensor scoring."""
    combos = report["combinations"]
    fused = combos["all"]
    t, r = fused["translation_m"]["mean"], fused["rotation_deg"]["mean"]
    per = singles_report["combinations"]
    singles = {s: per[s]["translation_m"]["mean"] for s in SINGLES if s in per}
    best = min(singles, key=singles.get)
    return [
        ("all-sensor fusion better than every single sensor (mean translation)",
         all(t < v for v in singles.values()), f"all {t:.3f} m vs best single {best} {singles[best]:.3f} m"),
        ("all-sensor fusion better than every single sensor (mean rotation)",
         all(r < per[s]["rotation_deg"]["mean"] for s in singles),
         f"all {r:.3f}° vs " + ", ".join(f"{s} {per[s]['rotation_deg']['mean']:.3f}°" for s in singles)),
        (f"mean error <= {GOAL_T_M} m / {GOAL_R_DEG}°", t <= GOAL_T_M and r <= GOAL_R_DEG,
         f"{t:.3f} m / {r:.3f}°"),
    ]


def main(argv: list[str] | None = None) -> int:
    """Run (or resume) the benchmark and print its table and goals."""
    ap = argparse.ArgumentParser(prog="accuracy.py", description=__doc__, epilog=EXAMPLES,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("bench_out/accuracy"), help="work folder")
    ap.add_argument("--seed", type=int, default=7, help="town seed (default 7)")
    ap.add_argument("--train-seed", type=int, default=0,
                    help="seed of the weights and the sample order (default 0): the spread between runs")
    ap.add_argument("--train-drives", type=int, default=4, help="train drives (default 4)")
    ap.add_argument("--train-duration", type=float, default=60.0,
                    help="seconds per train drive (default 60)")
    ap.add_argument("--val-duration", type=float, default=40.0,
                    help="seconds of the validation drive (default 40)")
    ap.add_argument("--test-duration", type=float, default=40.0,
                    help="seconds of the test drive (default 40)")
    ap.add_argument("--test-start-m", type=float, default=20.0, help="test start along the loop (default 20)")
    ap.add_argument("--image-size", type=int, default=128, help="camera size (default 128)")
    ap.add_argument("--lidar-columns", type=int, default=180, help="firings per sweep (default 180)")
    ap.add_argument("--epochs", type=int, default=10, help="training epochs: the fixed budget (default 10)")
    ap.add_argument("--workers", type=int, default=2, help="generator processes (default 2)")
    ap.add_argument("--force", action="store_true", help="redo every step")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    py = sys.executable
    script = Path(py).with_name("unloc")
    unloc = [str(script)] if script.exists() else [py, "-m", "unloc_stream"]
    train, val, test = drives(args)
    runner = Runner(out, 2 * (len(train) + 2) + 4, args.force)
    started = time.monotonic()
    timings: dict[str, float] = {}
    mcaps: list[Path] = []
    try:
        for role, spec in [*(("train", s) for s in train), ("val", val), ("test", test)]:
            seq = out / "data" / spec.sequence_name()
            t = time.monotonic()
            runner.step(f"generate-{spec.drive}", f"generate {spec.drive} ({spec.duration_s:g} s)", [seq],
                        None, [py, str(ROOT / "tools" / "synth" / "generate.py"), "--out", str(out / "data"),
                         "--seed", str(spec.seed), "--drive", spec.drive, "--duration", str(spec.duration_s),
                         "--route", spec.route, "--start-m", str(spec.start_m), "--image-size",
                         str(spec.image_width), "--lidar-columns", str(spec.lidar_columns), "--workers",
                         str(args.workers), "--force"])
            timings[f"generate {spec.drive}"] = time.monotonic() - t
            mcap = out / f"{spec.drive}.mcap"
            runner.step(f"convert-{spec.drive}", f"convert {spec.drive}", [mcap], seq.stat().st_mtime_ns,
                        [*unloc, "convert", "oxford", str(seq), "-o", str(mcap), "--force"])
            if role == "train":
                mcaps.append(mcap)
        test_mcap, val_mcap = out / f"{test.drive}.mcap", out / f"{val.drive}.mcap"
        model = out / "model.pt"
        t = time.monotonic()
        runner.step("train", f"train the small preset for {args.epochs} epochs on {len(mcaps)} drives",
                    [model], [m.stat().st_mtime_ns for m in (*mcaps, val_mcap)],
                    [*unloc, "train", *map(str, mcaps), "--val", str(val_mcap), "-o", str(model), "--force",
                     "--preset", "small", "--epochs", str(args.epochs), "--device", "cpu", "--cache-dir",
                     str(out / "cache"), "--seed", str(args.train_seed), *CPU_TRAIN_RECIPE])
        timings["train"] = time.monotonic() - t
        report_dir = out / "report"
        runner.step("score", "score the held-out test drive (Table II combinations)",
                    [report_dir / "report.json"], [model.stat().st_mtime_ns, test_mcap.stat().st_mtime_ns],
                    [*unloc, "score", str(test_mcap), "--model", str(model), "-o", str(out / "scored.mcap"),
                     "--force", "--report", str(report_dir), "--ablation", "--device", "cpu"])
        mean_dir = out / "report_mean"
        runner.step("score-mean", "score the same combinations fused with equal weights",
                    [mean_dir / "report.json"], [model.stat().st_mtime_ns, test_mcap.stat().st_mtime_ns],
                    [*unloc, "score", str(test_mcap), "--model", str(model), "--report", str(mean_dir),
                     "--ablation", "--fusion", "mean", "--device", "cpu"])
        singles_dir = out / "report_singles"
        runner.step("score-singles", "score every single sensor on the test drive",
                    [singles_dir / "report.json"], [model.stat().st_mtime_ns, test_mcap.stat().st_mtime_ns],
                    [*unloc, "score", str(test_mcap), "--model", str(model), "-o",
                     str(out / "scored_singles.mcap"), "--force", "--report", str(singles_dir),
                     "--device", "cpu"])
    except DemoError as exc:
        print(f"accuracy.py: error: {exc}", file=sys.stderr)
        return 2
    report = json.loads((report_dir / "report.json").read_text())
    mean_report = json.loads((mean_dir / "report.json").read_text())
    singles_report = json.loads((singles_dir / "report.json").read_text())
    print()
    print(table(report, f"Accuracy on the held-out synthetic drive (seed {args.seed}, {len(train)} train "
                        f"drives x {args.train_duration:g} s, {args.epochs} epochs, small preset, CPU)"))
    print(f"fusion: {report['meta'].get('fusion', '?')}")
    print()
    print(table(mean_report, "The same, fused with equal weights (DESIGN.md's mean)"))
    print()
    print(table(singles_report, "Every single sensor (fused: all of them, as 'all' above)",
                (*SINGLES, "fused"), "sensor"))
    print()
    results = goals(report, singles_report)
    for name, met, measured in results:
        print(f"  [{'met' if met else 'NOT met'}] {name}: {measured}")
    summary = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
               "timings_s": timings, "elapsed_s": time.monotonic() - started,
               "table": {n: report["combinations"][n] for n in TABLE_II if n in report["combinations"]},
               "table_mean_fusion": {n: mean_report["combinations"][n] for n in TABLE_II
                                     if n in mean_report["combinations"]},
               "fusion": report["meta"].get("fusion"),
               "singles": {n: singles_report["combinations"][n] for n in SINGLES
                           if n in singles_report["combinations"]},
               "goals": [{"goal": n, "met": m, "measured": s} for n, m, s in results]}
    (out / "accuracy.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {out / 'accuracy.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
