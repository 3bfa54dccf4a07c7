"""The unloc demo: a synthetic town, two drives through it, MCAP, training, live localization, scores.

Every step runs the real tools (the generator in tools/synth and the `unloc` CLI) and caches its
result under --out, so a second run skips what is done. At the end it prints the per-sensor and
fused error table (batch scoring with the paper's combinations) and the live pipeline's score, with
the MCAP files to open in Foxglove and the plots.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.synth.drive import DriveSpec  # noqa: E402

# A short CPU training run learns translation only with these (docs/model.md, "Learning on the synthetic
# town"): the paper's lr 1e-4 is too slow for a few hundred steps, and DESIGN.md's loss-weight start
# s_r = -3 weighs rotation ~20x and keeps the translation head at the mean position; a cosine decay
# of the rate to 0 ends the run converged (rotation 1.4-2.5 deg against 2.9-14 deg on the demo drives);
# 5 cm of point jitter keeps the LiDAR stream from memorising its scans ("Third round"). Training takes
# every labelled frame with its own pose (`--frames all`, the default): an epoch is ~5x the samples.
CPU_TRAIN_RECIPE = ["--lr", "3e-4", "--weight-decay", "0", "--loss-init", "0,0", "--schedule", "cosine",
                    "--point-jitter", "0.05", "--frames", "all"]

# Every single sensor, then the paper's Table II combinations.
DEMO_COMBINATIONS = "L1,L2,C1,C2,C3,R,L1+C1+R,L2+C2+R,L1+L2+R,all"

EXAMPLES = """examples:
  python tools/demo.py --out demo_out
  python tools/demo.py --out demo_out --epochs 6          # train longer (the cached data is reused)
  python tools/demo.py --out /tmp/demo_tiny --tiny        # seconds-long smoke run of every step
"""

# The --tiny model: the small preset shrunk so one epoch over a few samples takes seconds.
TINY_CONFIG = {"image_size": 32, "radar_size": 32, "grid_size": [16, 12, 8], "max_points": 256,
               "point_mlp": [16, 16], "cb_channels": 8, "cbd_channels": [8, 8, 8, 8], "resnet_width": 8,
               "resnet_layers": [1, 1], "ft_channels": [[16], [16], [16]], "feature_dim": 32, "num_slots": 4,
               "slot_iters": 1, "slot_mlp_hidden": 32, "shared_fc": [64], "head_fc": [64, 32]}


@dataclass(frozen=True)
class DemoPlan:
    """Sizes of one demo run."""

    train: DriveSpec
    test: DriveSpec
    epochs: int
    config: dict[str, object] = field(default_factory=dict)
    replay_rate: float = 1.0


def plan(tiny: bool, epochs: int | None, seed: int) -> DemoPlan:
    """The demo's drives and training budget (or the scaled-down ones of --tiny)."""
    if tiny:
        common = {"seed": seed, "image_width": 32, "image_height": 32, "lidar_columns": 48}
        return DemoPlan(DriveSpec(drive="demo-train", duration_s=2.5, **common),
                        DriveSpec(drive="demo-test", duration_s=2.0, start_m=3.0, **common),
                        epochs or 1, TINY_CONFIG)
    common = {"seed": seed, "image_width": 128, "image_height": 128, "lidar_columns": 180}
    return DemoPlan(DriveSpec(drive="demo-train", duration_s=30.0, **common),
                    DriveSpec(drive="demo-test", duration_s=20.0, start_m=15.0, **common),
                    epochs or 3)


class DemoError(Exception):
    """A step failed; the message names the step and the command."""


class Runner:
    """Runs the numbered steps, skipping those whose outputs and parameters are already in place."""

    def __init__(self, out: Path, total: int, force: bool) -> None:
        self.out = out
        self.total = total
        self.force = force
        self.index = 0
        self.started = time.monotonic()
        self.stamps = out / ".demo-steps"
        self.stamps.mkdir(parents=True, exist_ok=True)

    def step(self, key: str, title: str, outputs: list[Path], params: object, cmd: list[str]) -> bool:
        """Run one step unless cached; returns True when it ran."""
        self.index += 1
        stamp = self.stamps / f"{key}.json"
        # Paths relative to the work folder and the checkout, so a moved or copied folder stays cached.
        want = (json.dumps({"params": params, "cmd": cmd}, sort_keys=True, default=str)
                .replace(str(self.out), "$OUT").replace(str(ROOT), "$ROOT"))
        head = f"[{self.index}/{self.total}] {title}"
        cached = stamp.exists() and stamp.read_text() == want and all(p.exists() for p in outputs)
        if cached and not self.force:
            print(f"{head}: cached ({', '.join(self._rel(p) for p in outputs)})", flush=True)
            return False
        print(f"{head} ... (elapsed {self._elapsed()})", flush=True)
        stamp.unlink(missing_ok=True)
        t = time.monotonic()
        res = subprocess.run(cmd, cwd=ROOT)
        if res.returncode != 0:
            raise DemoError(f"step {self.index} ({title}) failed with exit code {res.returncode}: "
                            f"{' '.join(cmd)}")
        missing = [str(p) for p in outputs if not p.exists()]
        if missing:
            raise DemoError(f"step {self.index} ({title}) did not write {', '.join(missing)}")
        stamp.write_text(want)
        print(f"{head}: done in {time.monotonic() - t:.0f} s", flush=True)
        return True

    def _elapsed(self) -> str:
        s = int(time.monotonic() - self.started)
        return f"{s // 60}m{s % 60:02d}s"

    def _rel(self, p: Path) -> str:
        try:
            return str(p.relative_to(self.out))
        except ValueError:
            return str(p)


def run_demo(out: Path, tiny: bool = False, epochs: int | None = None, seed: int = 1, force: bool = False,
             workers: int = 2) -> dict[str, Path]:
    """Run (or resume) the whole demo under `out`; returns the paths it printed."""
    p = plan(tiny, epochs, seed)
    out = out.resolve()
    data = out / "data"
    py = sys.executable
    script = Path(py).with_name("unloc")
    unloc_cmd = [str(script)] if script.exists() else [py, "-m", "unloc_stream"]
    r = Runner(out, 9, force)
    mcap = {}
    for role, spec in (("train", p.train), ("test", p.test)):
        seq = data / spec.sequence_name()
        cmd = [py, str(ROOT / "tools" / "synth" / "generate.py"), "--out", str(data),
               "--seed", str(spec.seed), "--drive", spec.drive, "--duration", str(spec.duration_s),
               "--route", spec.route,
               "--start-m", str(spec.start_m), "--image-size", f"{spec.image_width}x{spec.image_height}",
               "--lidar-columns", str(spec.lidar_columns), "--workers", str(workers), "--force"]
        r.step(f"generate-{role}", f"generate the {role} drive ({spec.duration_s:g} s) -> {seq.name}",
               [seq], None, cmd)
        mcap[role] = out / f"{role}.mcap"
        r.step(f"convert-{role}", f"convert the {role} drive to MCAP", [mcap[role]], seq.stat().st_mtime_ns,
               [*unloc_cmd, "convert", "oxford", str(seq), "-o", str(mcap[role]), "--force"])
    model = out / "model.pt"
    train_cmd = [*unloc_cmd, "train", str(mcap["train"]), "-o", str(model), "--force", "--preset", "small",
                 "--epochs", str(p.epochs), "--cache-dir", str(out / "cache"), *CPU_TRAIN_RECIPE]
    if p.config:
        config = out / "model_config.json"
        config.write_text(json.dumps(p.config, indent=1) + "\n")
        train_cmd += ["--config", str(config)]
    r.step("train", f"train the small preset for {p.epochs} epoch(s) on the train drive", [model],
           [p.config, mcap["train"].stat().st_mtime_ns], train_cmd)
    live = out / "live.mcap"
    summary = out / "live_summary.json"
    r.step("pipeline", "run the live pipeline (replay -> Zenoh -> worker -> recorder) on the test drive",
           [live, summary], [model.stat().st_mtime_ns, mcap["test"].stat().st_mtime_ns],
           [*unloc_cmd, "pipeline", str(mcap["test"]), "--model", str(model), "-o", str(live), "--force",
            "--rate", str(p.replay_rate), "--summary-json", str(summary)])
    live_report = out / "live_report"
    r.step("score-live", "score the live poses against the ground truth", [live_report / "report.md"],
           live.stat().st_mtime_ns,
           [*unloc_cmd, "score", str(live), "--truth", str(mcap["test"]), "--report", str(live_report)])
    scored = out / "scored.mcap"
    report = out / "report"
    r.step("score", "score every sensor and the paper's combinations on the test drive (retrieval "
           "refinement), beside the place-recognition baseline",
           [scored, report / "report.md"], [model.stat().st_mtime_ns, mcap["test"].stat().st_mtime_ns],
           [*unloc_cmd, "score", str(mcap["test"]), "--model", str(model), "-o", str(scored), "--force",
            "--report", str(report), "--combinations", DEMO_COMBINATIONS, "--refine", "retrieval",
            "--baseline", str(mcap["train"])])
    regression = out / "report_regression"
    r.step("score-regression", "score the same with the paper's regression only",
           [regression / "report.md"], [model.stat().st_mtime_ns, mcap["test"].stat().st_mtime_ns],
           [*unloc_cmd, "score", str(mcap["test"]), "--model", str(model), "--report", str(regression),
            "--combinations", DEMO_COMBINATIONS, "--refine", "none"])
    return {"train": mcap["train"], "test": mcap["test"], "live": live, "scored": scored, "report": report,
            "live_report": live_report, "regression": regression}


def _table(report_md: Path, count: int = 2) -> str:
    """The first `count` Markdown tables of a report.md."""
    tables: list[list[str]] = []
    inside = False
    for line in report_md.read_text().splitlines():
        if line.startswith("|"):
            if not inside:
                tables.append([])
            tables[-1].append(line)
        inside = line.startswith("|")
    return "\n\n".join("\n".join(t) for t in tables[:count]) if tables else report_md.read_text()


def comparison(report_json: Path, regression_json: Path | None = None) -> str:
    """Per combination: the model (retrieval refinement), the paper's regression alone, the
    place-recognition baseline on the same samples and the model / baseline ratio."""
    from unloc_stream.baseline import RATIO_FLOOR_M

    doc = json.loads(report_json.read_text())
    reg = json.loads(regression_json.read_text())["combinations"] if regression_json else {}
    base = doc.get("baseline", {})
    lines = ["| combination | UnLoc + retrieval: mean t (m), r (°) | regression only | place-recognition "
             f"baseline | ratio (÷ max(baseline, {RATIO_FLOOR_M} m)) |", "|---|---|---|---|---|"]
    for name, c in doc["combinations"].items():
        cells = [f"{c['translation_m']['mean']:.2f}, {c['rotation_deg']['mean']:.2f}°"]
        r = reg.get(name)
        cells.append(f"{r['translation_m']['mean']:.2f}, {r['rotation_deg']['mean']:.2f}°" if r else "—")
        b = base.get(name)
        cells.append(f"{b['translation_m']['mean']:.2f}, {b['rotation_deg']['mean']:.2f}°" if b else "—")
        cells.append(f"{b['ratio_translation']:.2f}" if b and b.get("ratio_translation") is not None else "—")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def print_summary(paths: dict[str, Path], elapsed_s: float) -> None:
    """The closing table and the paths to look at."""
    print()
    print("Per-sensor and fused localization error on the held-out test drive (batch scoring), beside "
          "the paper's regression alone and a place-recognition baseline on the same samples:")
    regression = paths.get("regression")
    print(comparison(paths["report"] / "report.json",
                     regression / "report.json" if regression is not None else None))
    meta = json.loads((paths["report"] / "report.json").read_text()).get("meta", {})
    print(f"fusion: {meta.get('fusion', 'mean (equal weights)')}")
    print()
    print("Live pipeline (Zenoh replay -> worker -> recorder), scored against the ground truth:")
    print(_table(paths["live_report"] / "report.md"))
    print()
    print("MCAP files (open them in Foxglove or Lichtblick):")
    for key in ("train", "test", "live", "scored"):
        print(f"  {key:7s} {paths[key]}")
    plots = sorted(paths["report"].glob("*.png")) + sorted(paths["live_report"].glob("*.png"))
    print("Plots:")
    for plot in plots:
        print(f"  {plot}")
    print(f"Reports: {paths['report'] / 'report.md'}, {paths['live_report'] / 'report.md'}")
    print(f"demo finished in {elapsed_s:.0f} s")


def main(argv: list[str] | None = None) -> int:
    """Command line of `make demo`."""
    ap = argparse.ArgumentParser(prog="demo.py", description=__doc__, epilog=EXAMPLES,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("demo_out"), help="work folder (default demo_out)")
    ap.add_argument("--tiny", action="store_true", help="tiny drives and model: a smoke run of every step")
    ap.add_argument("--epochs", type=int, default=None, help="training epochs (default 3; --tiny 1)")
    ap.add_argument("--seed", type=int, default=1, help="town seed (default 1)")
    ap.add_argument("--workers", type=int, default=2, help="generator processes (default 2)")
    ap.add_argument("--force", action="store_true", help="redo every step, ignoring the cache")
    ap.add_argument("--clean", action="store_true", help="delete --out first")
    args = ap.parse_args(argv)
    if args.clean and args.out.exists():
        shutil.rmtree(args.out)
    started = time.monotonic()
    try:
        paths = run_demo(args.out, tiny=args.tiny, epochs=args.epochs, seed=args.seed, force=args.force,
                         workers=1 if args.tiny else args.workers)
    except DemoError as exc:
        print(f"demo.py: error: {exc}", file=sys.stderr)
        return 2
    print_summary(paths, time.monotonic() - started)
    return 0


if __name__ == "__main__":
    sys.exit(main())
