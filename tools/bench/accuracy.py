"""Accuracy benchmark: a fixed synthetic town, several train drives, held-out test drives, the small
preset trained for a fixed number of epochs on CPU.

The train drives follow the town's outer loop on different days (other parked cars, road works, light,
speed, lane position, sensor timing). The test drive is another day on the same streets, starting inside
the stretch the train drives cover; the harder test drive runs those streets the other way round, in the
other lane. A validation drive gives each sensor's held-out error, which the fusion weights by. UnLoc is
scored with the retrieval refinement and with the paper's regression alone, beside a place-recognition
baseline on the same samples (database: the train drives). Every step is cached under --out.
Goals reported against: fused <= 0.5 m / 0.3° and better than every single sensor, every single sensor
<= 2x its baseline, losing any one sensor costing <= 20 % of the fused error (the paper: 1.40 m / 0.48°
on real Oxford data with all sensors).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tools.demo import CPU_TRAIN_RECIPE, DemoError, Runner, convert_call, score_call  # noqa: E402
from tools.synth.drive import DriveSpec  # noqa: E402
from unloc_stream.batch.evaluation import ScoreSettings  # noqa: E402
from unloc_stream.batch.training import TrainSettings, train  # noqa: E402

EXAMPLES = """examples:
  python tools/bench/accuracy.py --out bench_out/accuracy
  python tools/bench/accuracy.py --out bench_out/accuracy --epochs 6 --train-drives 6
  python tools/bench/accuracy.py --out bench_out/accuracy_s1 --train-seed 1   # another training run
  python tools/bench/accuracy.py --out /tmp/acc_quick --train-drives 2 --train-duration 20 \\
      --test-duration 15 --epochs 2
"""

TABLE_II = ("L1", "L2", "C1", "R", "L1+C1+R", "L2+C2+R", "L1+L2+R", "all")
SINGLES = ("L1", "L2", "C1", "C2", "C3", "R")
# Every single sensor, the paper's combinations, and all sensors but one (the cost of losing one).
LEAVE_ONE_OUT = tuple("+".join(x for x in SINGLES if x != s) for s in SINGLES)
COMBINATIONS = (*SINGLES, *TABLE_II[4:], *LEAVE_ONE_OUT)
GOAL_T_M, GOAL_R_DEG = 0.5, 0.3
GOAL_SINGLE_RATIO = 2.0
GOAL_LOSE_ONE = 0.20


def drives(args: argparse.Namespace) -> tuple[list[DriveSpec], DriveSpec, DriveSpec, DriveSpec]:
    """The benchmark's fixed train drives, its validation drive, its held-out test drive (same direction,
    another day) and its harder test drive (the loop the other way round, in the other lane)."""
    common = {"seed": args.seed, "image_width": args.image_size, "image_height": args.image_size,
              "lidar_columns": args.lidar_columns}
    train = [DriveSpec(drive=f"accuracy-train-{k + 1}", duration_s=args.train_duration, start_m=0.0,
                       route="outer", **common) for k in range(args.train_drives)]
    val = DriveSpec(drive="accuracy-val", duration_s=args.val_duration, start_m=0.0, route="outer", **common)
    test = DriveSpec(drive="accuracy-test", duration_s=args.test_duration, start_m=args.test_start_m,
                     route="outer", **common)
    hard = DriveSpec(drive="accuracy-reverse", duration_s=args.hard_duration, start_m=args.hard_start_m,
                     route="outer-reverse", **common)
    return train, val, test, hard


def table(report: dict, regression: dict, title: str) -> str:
    """One row per combination: UnLoc with retrieval, the regression alone, the baseline, the ratio."""
    lines = [title, f"{'combination':22s} {'samples':>7s} {'UnLoc t (m)':>11s} {'r (°)':>6s} "
             f"{'regression t':>12s} {'r (°)':>6s} {'baseline t':>10s} {'r (°)':>6s} {'ratio':>6s}"]
    base = report.get("baseline", {})
    for name, c in report["combinations"].items():
        g = regression["combinations"].get(name)
        b = base.get(name)
        lines.append(
            f"{name:22s} {c['count']:7d} {c['translation_m']['mean']:11.3f} {c['rotation_deg']['mean']:6.2f} "
            + (f"{g['translation_m']['mean']:12.3f} {g['rotation_deg']['mean']:6.2f} " if g
               else f"{'—':>19s} ")
            + (f"{b['translation_m']['mean']:10.3f} {b['rotation_deg']['mean']:6.2f} "
               f"{b['ratio_translation']:6.2f}" if b else ""))
    return "\n".join(lines)


def goals(report: dict) -> list[tuple[str, bool, str]]:
    """The benchmark's goals on one split: (name, met, measured)."""
    combos = report["combinations"]
    base = report.get("baseline", {})
    fused = combos["all"]
    t, r = fused["translation_m"]["mean"], fused["rotation_deg"]["mean"]
    singles = {s: combos[s]["translation_m"]["mean"] for s in SINGLES if s in combos}
    best = min(singles, key=singles.get)
    out = [
        (f"fused mean error <= {GOAL_T_M} m / {GOAL_R_DEG}°", t <= GOAL_T_M and r <= GOAL_R_DEG,
         f"{t:.3f} m / {r:.3f}°"),
        ("fused better than every single sensor (mean translation)", all(t < v for v in singles.values()),
         f"all {t:.3f} m vs best single {best} {singles[best]:.3f} m"),
    ]
    ratios = {s: base[s]["ratio_translation"] for s in singles if s in base}
    if ratios:
        worst = max(ratios, key=ratios.get)
        out.append((f"every single sensor <= {GOAL_SINGLE_RATIO}x its baseline (max(baseline, 0.5 m))",
                    all(v <= GOAL_SINGLE_RATIO for v in ratios.values()),
                    ", ".join(f"{s} {v:.2f}" for s, v in ratios.items()) + f" (worst {worst})"))
    lost = {s: combos[c]["translation_m"]["mean"] / max(t, 1e-9) - 1.0
            for s, c in zip(SINGLES, LEAVE_ONE_OUT, strict=True) if c in combos}
    if lost:
        worst = max(lost, key=lost.get)
        out.append((f"losing any one sensor costs <= {GOAL_LOSE_ONE:.0%} of the fused error",
                    all(v <= GOAL_LOSE_ONE for v in lost.values()),
                    ", ".join(f"without {s} {v:+.0%}" for s, v in lost.items()) + f" (worst {worst})"))
    return out


def main(argv: list[str] | None = None) -> int:
    """Run (or resume) the benchmark and print its tables and goals."""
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
    ap.add_argument("--hard-duration", type=float, default=30.0,
                    help="seconds of the harder, reversed test drive (default 30)")
    ap.add_argument("--hard-start-m", type=float, default=260.0,
                    help="its start along the reversed loop (default 260: the streets the train drives "
                         "cover, driven the other way in the other lane)")
    ap.add_argument("--image-size", type=int, default=128, help="camera size (default 128)")
    ap.add_argument("--lidar-columns", type=int, default=180, help="firings per sweep (default 180)")
    ap.add_argument("--epochs", type=int, default=1, help="training epochs: the fixed budget (default 1)")
    ap.add_argument("--workers", type=int, default=2, help="generator processes (default 2)")
    ap.add_argument("--force", action="store_true", help="redo every step")
    args = ap.parse_args(argv)
    out = args.out.resolve()
    py = sys.executable
    script = Path(py).with_name("unloc")
    unloc = [str(script)] if script.exists() else [py, "-m", "unloc_stream"]
    train_drives, val, test, hard = drives(args)
    runner = Runner(out, 2 * (len(train_drives) + 3) + 5, args.force)
    started = time.monotonic()
    timings: dict[str, float] = {}
    mcaps: list[Path] = []
    combos = ",".join(COMBINATIONS)
    try:
        roles = [*(("train", s) for s in train_drives), ("val", val), ("test", test), ("hard", hard)]
        for role, spec in roles:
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
                        [*unloc, "convert", "oxford", str(seq), "-o", str(mcap), "--force"],
                        call=convert_call(seq, mcap))
            if role == "train":
                mcaps.append(mcap)
        val_mcap = out / f"{val.drive}.mcap"
        model = out / "model.pt"
        t = time.monotonic()
        training = TrainSettings(files=tuple(mcaps), val=(val_mcap,), output=model, force=True,
                                 preset="small", epochs=args.epochs, device="cpu", cache_dir=out / "cache",
                                 seed=args.train_seed, **CPU_TRAIN_RECIPE)  # type: ignore[arg-type]
        runner.step("train", f"train the small preset for {args.epochs} epochs on {len(mcaps)} drives",
                    [model], {"inputs": [m.stat().st_mtime_ns for m in (*mcaps, val_mcap)],
                              "settings": training.record()},
                    ["train"], inputs=[*mcaps, val_mcap], call=lambda: train(training))
        timings["train"] = time.monotonic() - t
        reports: dict[str, tuple[Path, Path]] = {}
        for split, spec, mode in (("test", test, "retrieval"), ("reverse", hard, "retrieval-turned")):
            drive = out / f"{spec.drive}.mcap"
            stamp = [model.stat().st_mtime_ns, drive.stat().st_mtime_ns]
            refined, regression = out / f"report_{split}", out / f"report_{split}_regression"
            t = time.monotonic()
            runner.step(f"score-{split}", f"score the {split} drive (--refine {mode}, beside the "
                        "place-recognition baseline)", [refined / "report.json"], stamp,
                        [*unloc, "score", str(drive), "--model", str(model), "--report", str(refined),
                         "--combinations", combos, "--refine", mode, "--device", "cpu", "--baseline",
                         ",".join(map(str, mcaps))],
                        call=score_call(ScoreSettings(files=(drive,), model=model, report=refined,
                                                      combinations=combos, refine=mode, device="cpu",
                                                      baseline=tuple(mcaps))))
            runner.step(f"score-{split}-regression", f"score the {split} drive (the paper's regression)",
                        [regression / "report.json"], stamp,
                        [*unloc, "score", str(drive), "--model", str(model), "--report", str(regression),
                         "--combinations", combos, "--refine", "none", "--device", "cpu"],
                        call=score_call(ScoreSettings(files=(drive,), model=model, report=regression,
                                                      combinations=combos, refine="none", device="cpu")))
            timings[f"score {split}"] = time.monotonic() - t
            reports[split] = (refined, regression)
    except DemoError as exc:
        print(f"accuracy.py: error: {exc}", file=sys.stderr)
        return 2
    summary: dict[str, object] = {
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "timings_s": timings, "elapsed_s": time.monotonic() - started}
    titles = {"test": f"In-distribution: another day on the train drives' streets ({test.duration_s:g} s)",
              "reverse": f"Harder: the same streets driven the other way, in the other lane "
                         f"({hard.duration_s:g} s)"}
    for split, (refined, regression) in reports.items():
        report = json.loads((refined / "report.json").read_text())
        reg = json.loads((regression / "report.json").read_text())
        print()
        print(table(report, reg, f"{titles[split]}; seed {args.seed}, {len(train_drives)} train drives x "
                                 f"{args.train_duration:g} s, {args.epochs} epochs, small preset, CPU"))
        print(f"fusion: {report['meta'].get('fusion', '?')}")
        results = goals(report)
        for name, met, measured in results:
            print(f"  [{'met' if met else 'NOT met'}] {name}: {measured}")
        summary[split] = {"combinations": report["combinations"], "baseline": report.get("baseline", {}),
                          "regression": reg["combinations"], "fusion": report["meta"].get("fusion"),
                          "goals": [{"goal": n, "met": m, "measured": x} for n, m, x in results]}
    (out / "accuracy.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {out / 'accuracy.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
