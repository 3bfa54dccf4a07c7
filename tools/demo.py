"""The unloc demo: a synthetic town, two drives through it, MCAP, training, live localization, scores.

Every step runs the real tools (the generator in tools/synth and the `unloc` CLI) and caches its
result under --out, keyed on the code it runs, its command and its inputs, so a second run skips what
is done and a run after a code change redoes what the change touches. At the end it prints the per-sensor and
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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tools.synth.drive import DriveSpec  # noqa: E402
from unloc_stream.batch.evaluation import ScoreSettings  # noqa: E402
from unloc_stream.batch.training import TrainSettings, train  # noqa: E402

# A short CPU training run learns translation only with these (docs/model.md, "Learning on the synthetic
# town"): the paper's lr 1e-4 is too slow for a few hundred steps, and DESIGN.md's loss-weight start
# s_r = -3 weighs rotation ~20x and keeps the translation head at the mean position; a cosine decay
# of the rate to 0 ends the run converged (rotation 1.4-2.5 deg against 2.9-14 deg on the demo drives);
# 5 cm of point jitter keeps the LiDAR stream from memorising its scans ("Third round"). Training takes
# every labelled frame with its own pose (`--frames all`, the default): an epoch is ~5x the samples.
CPU_TRAIN_RECIPE: dict[str, object] = {"lr": 3e-4, "weight_decay": 0.0, "loss_init": "0,0",
                                       "schedule": "cosine", "point_jitter": 0.05, "frames": "all"}
"""TrainSettings fields of the recipe."""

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
    val: DriveSpec
    """A drive of another day on the train drive's streets: the held-out errors the fusion weighs by
    (frames held out of the train drive itself sit between map frames of the same pass, so their
    retrieval errors are centimetres and say nothing of another day)."""
    epochs: int
    config: dict[str, object] = field(default_factory=dict)
    replay_rate: float = 1.0


def plan(tiny: bool, epochs: int | None, seed: int) -> DemoPlan:
    """The demo's drives and training budget (or the scaled-down ones of --tiny)."""
    if tiny:
        common = {"seed": seed, "image_width": 32, "image_height": 32, "lidar_columns": 48}
        return DemoPlan(DriveSpec(drive="demo-train", duration_s=2.5, **common),
                        DriveSpec(drive="demo-test", duration_s=2.0, start_m=3.0, **common),
                        DriveSpec(drive="demo-val", duration_s=1.5, start_m=2.0, **common),
                        epochs or 1, TINY_CONFIG)
    common = {"seed": seed, "image_width": 128, "image_height": 128, "lidar_columns": 180}
    return DemoPlan(DriveSpec(drive="demo-train", duration_s=30.0, **common),
                    DriveSpec(drive="demo-test", duration_s=20.0, start_m=15.0, **common),
                    DriveSpec(drive="demo-val", duration_s=10.0, start_m=100.0, **common),
                    epochs or 3)


class DemoError(Exception):
    """A step failed; the message names the step and the command."""


UNLOC_CODE: tuple[str, ...] = ("unloc_core", "unloc_stream")
"""The source a step of the `unloc` CLI depends on (every file of both packages, data files included)."""
GENERATOR_CODE: tuple[str, ...] = ("tools/synth", "tools/fixtures", "unloc_core", "unloc_stream")
"""The source a generation step depends on: the generator, the fixture writers it uses, and the packages
it imports from."""


def source_digest(root: Path, parts: tuple[str, ...]) -> str:
    """sha256 over the relative path and bytes of every file under `parts` (folders or files below
    `root`), caches (__pycache__, .pyc) left out: the code a step's result depends on."""
    import hashlib

    h = hashlib.sha256()
    for part in sorted(parts):
        base = root / part
        files = [base] if base.is_file() else sorted(q for q in base.rglob("*") if q.is_file())
        for f in files:
            rel = f.relative_to(root).as_posix()
            if "__pycache__" in f.parts or f.suffix == ".pyc":
                continue
            h.update(rel.encode() + b"\0" + hashlib.sha256(f.read_bytes()).digest())
    return h.hexdigest()


class Runner:
    """Runs the numbered steps, skipping those whose outputs exist and whose key is unchanged.

    A step's key holds what its result depends on: a digest of the source it runs (`code`: UNLOC_CODE for
    the `unloc` CLI, GENERATOR_CODE for the generator, which a command running tools/synth gets by
    default), its command and settings (`params`), and its inputs: for a file an earlier step wrote, that
    step's key (so a step re-run for new code re-runs everything downstream); for any other file, its
    size and time. Inputs are the `inputs` given plus every command argument that is an earlier step's
    output. Paths are written relative to the work folder and the checkout, so a folder moved or copied
    with its times stays cached. Each step says whether it came from the cache and, when it runs again,
    what changed; after the last step one line lists the steps taken from the cache."""

    def __init__(self, out: Path, total: int, force: bool, root: Path = ROOT) -> None:
        self.out = out
        self.total = total
        self.force = force
        self.root = root
        self.index = 0
        self.started = time.monotonic()
        self.stamps = out / ".demo-steps"
        self.stamps.mkdir(parents=True, exist_ok=True)
        self.produced: dict[Path, str] = {}  # output path -> the key of the step that writes it
        self.cached: list[str] = []
        self._digests: dict[tuple[str, ...], str] = {}

    def _relative(self, text: str) -> str:
        return text.replace(str(self.out), "$OUT").replace(str(self.root), "$ROOT")

    def _code(self, parts: tuple[str, ...]) -> str:
        if parts not in self._digests:
            self._digests[parts] = source_digest(self.root, parts)
        return self._digests[parts]

    def _input(self, path: Path) -> object:
        """What an input contributes to a key: its producer's key, else its size and time (a folder's
        files by relative path)."""
        path = Path(path)
        if path in self.produced:
            return {"step": self.produced[path]}
        if not path.exists():
            return None
        files = sorted(q for q in path.rglob("*") if q.is_file()) if path.is_dir() else [path]
        return [[self._relative(str(f)), f.stat().st_size, f.stat().st_mtime_ns] for f in files]

    def key(self, outputs: list[Path], params: object, cmd: list[str], inputs: list[Path] | tuple = (),
            code: tuple[str, ...] | None = None) -> dict[str, object]:
        """The parts a step's result depends on, as they go into its stamp."""
        if code is None:
            synth = str(self.root / "tools" / "synth")
            code = GENERATOR_CODE if any(str(a).startswith(synth) for a in cmd) else UNLOC_CODE
        named = {Path(a) for a in cmd if Path(a) in self.produced}
        ins = sorted({Path(p) for p in inputs} | named, key=str)
        rel = self._relative
        return {"code": {"parts": list(code), "sha256": self._code(tuple(code))},
                "cmd": rel(json.dumps(cmd, default=str)),
                "params": rel(json.dumps(params, sort_keys=True, default=str)),
                "inputs": {rel(str(p)): self._input(p) for p in ins}}

    def step(self, key: str, title: str, outputs: list[Path], params: object, cmd: list[str],
             inputs: list[Path] | tuple = (), code: tuple[str, ...] | None = None,
             call: Callable[[], object] | None = None) -> bool:
        """Run one step unless cached; returns True when it ran. `inputs`: files or folders the step reads
        (beside those of its command that an earlier step wrote); `code`: the source folders its result
        depends on (default: see the class); `call`: a library call run in this process instead of `cmd`
        (whose words then only name the step in its key)."""
        import hashlib

        self.index += 1
        stamp = self.stamps / f"{key}.json"
        parts = self.key(outputs, params, cmd, inputs, code)
        want = json.dumps(parts, sort_keys=True)
        digest = hashlib.sha256(want.encode()).hexdigest()
        for p in outputs:
            self.produced[Path(p)] = digest
        head = f"[{self.index}/{self.total}] {title}"
        try:
            old = json.loads(stamp.read_text()) if stamp.exists() else None
        except ValueError:
            old = None
        have = all(p.exists() for p in outputs)
        if old == parts and have and not self.force:
            print(f"{head}: cached ({', '.join(self._rel(p) for p in outputs)})", flush=True)
            self.cached.append(f"{self.index} {key}")
            self._last()
            return False
        print(f"{head} ... {self._why(old, parts, have)}(elapsed {self._elapsed()})", flush=True)
        stamp.unlink(missing_ok=True)
        t = time.monotonic()
        if call is not None:
            from unloc_stream.errors import UnlocError

            try:
                call()
            except UnlocError as exc:
                raise DemoError(f"step {self.index} ({title}) failed: {exc}") from None
        else:
            res = subprocess.run(cmd, cwd=self.root)
            if res.returncode != 0:
                raise DemoError(f"step {self.index} ({title}) failed with exit code {res.returncode}: "
                                f"{' '.join(cmd)}")
        missing = [str(p) for p in outputs if not p.exists()]
        if missing:
            raise DemoError(f"step {self.index} ({title}) did not write {', '.join(missing)}")
        stamp.write_text(want)
        print(f"{head}: done in {time.monotonic() - t:.0f} s", flush=True)
        self._last()
        return True

    def _why(self, old: object, parts: dict[str, object], have: bool) -> str:
        """Why a step runs again: "(run again: new code) ", "(run again: new inputs) ", ..."""
        if self.force:
            return "(--force) "
        if not isinstance(old, dict):
            return ""
        if "code" not in old:
            return "(run again: a stamp of an older demo, without the code's digest) "
        names = {"code": "new code", "cmd": "new command", "params": "new settings", "inputs": "new inputs"}
        changed = [text for k, text in names.items() if old.get(k) != parts.get(k)]
        if not have:
            changed.append("an output is missing")
        return f"(run again: {', '.join(changed)}) "

    def _last(self) -> None:
        """After the last step: which steps came from the cache."""
        if self.index != self.total:
            return
        if self.cached:
            print(f"steps from the cache: {len(self.cached)} of {self.total} ({', '.join(self.cached)})",
                  flush=True)
        else:
            print(f"steps from the cache: none of {self.total}", flush=True)

    def _elapsed(self) -> str:
        s = int(time.monotonic() - self.started)
        return f"{s // 60}m{s % 60:02d}s"

    def _rel(self, p: Path) -> str:
        try:
            return str(p.relative_to(self.out))
        except ValueError:
            return str(p)


def convert_call(seq: Path, mcap: Path) -> Callable[[], object]:
    """`unloc convert oxford SEQ -o MCAP --force` as the library call (the command names the step)."""
    from unloc_stream.datasets.convert import ConvertSettings, convert

    return lambda: convert("oxford", seq, mcap, ConvertSettings(force=True))


def score_call(settings: ScoreSettings) -> Callable[[], object]:
    """`unloc score` with these settings as the library call (the command names the step)."""
    from unloc_stream.batch.evaluation import evaluate

    return lambda: evaluate(settings)


def run_demo(out: Path, tiny: bool = False, epochs: int | None = None, seed: int = 1, force: bool = False,
             workers: int = 2) -> dict[str, Path]:
    """Run (or resume) the whole demo under `out`; returns the paths it printed."""
    p = plan(tiny, epochs, seed)
    out = out.resolve()
    data = out / "data"
    py = sys.executable
    script = Path(py).with_name("unloc")
    unloc_cmd = [str(script)] if script.exists() else [py, "-m", "unloc_stream"]
    r = Runner(out, 11, force)
    mcap = {}
    for role, spec in (("train", p.train), ("test", p.test), ("val", p.val)):
        seq = data / spec.sequence_name()
        cmd = [py, str(ROOT / "tools" / "synth" / "generate.py"), "--out", str(data),
               "--seed", str(spec.seed), "--drive", spec.drive, "--duration", str(spec.duration_s),
               "--route", spec.route,
               "--start-m", str(spec.start_m), "--image-size", f"{spec.image_width}x{spec.image_height}",
               "--lidar-columns", str(spec.lidar_columns), "--workers", str(workers), "--force"]
        r.step(f"generate-{role}", f"generate the {role} drive ({spec.duration_s:g} s) -> {seq.name}",
               [seq], None, cmd, code=GENERATOR_CODE)
        mcap[role] = out / f"{role}.mcap"
        r.step(f"convert-{role}", f"convert the {role} drive to MCAP", [mcap[role]], None,
               [*unloc_cmd, "convert", "oxford", str(seq), "-o", str(mcap[role]), "--force"],
               inputs=[seq], code=UNLOC_CODE, call=convert_call(seq, mcap[role]))
    model = out / "model.pt"
    config = None
    if p.config:
        config = out / "model_config.json"
        config.write_text(json.dumps(p.config, indent=1) + "\n")
    training = TrainSettings(files=(mcap["train"],), val=(mcap["val"],), output=model, force=True,
                             preset="small", epochs=p.epochs, cache_dir=out / "cache", config=config,
                             **CPU_TRAIN_RECIPE)  # type: ignore[arg-type]
    r.step("train", f"train the small preset for {p.epochs} epoch(s) on the train drive", [model],
           {"config": p.config, "settings": training.record()}, ["train"],
           inputs=[mcap["train"], mcap["val"]],
           code=UNLOC_CODE, call=lambda: train(training))
    live = out / "live.mcap"
    summary = out / "live_summary.json"
    r.step("pipeline", "run the live pipeline (replay -> Zenoh -> worker -> recorder) on the test drive",
           [live, summary], None, inputs=[model, mcap["test"]], code=UNLOC_CODE,
           cmd=[*unloc_cmd, "pipeline", str(mcap["test"]), "--model", str(model), "-o", str(live), "--force",
            "--rate", str(p.replay_rate), "--summary-json", str(summary)])
    live_report = out / "live_report"
    r.step("score-live", "score the live poses against the ground truth", [live_report / "report.md"],
           None, inputs=[live, mcap["test"]], code=UNLOC_CODE,
           cmd=[*unloc_cmd, "score", str(live), "--truth", str(mcap["test"]), "--report", str(live_report)],
           call=score_call(ScoreSettings(files=(live,), truth=mcap["test"], report=live_report)))
    scored = out / "scored.mcap"
    report = out / "report"
    r.step("score", "score every sensor and the paper's combinations on the test drive (retrieval "
           "refinement), beside the place-recognition baseline",
           [scored, report / "report.md"], None, inputs=[model, mcap["test"], mcap["train"]], code=UNLOC_CODE,
           cmd=[*unloc_cmd, "score", str(mcap["test"]), "--model", str(model), "-o", str(scored), "--force",
            "--report", str(report), "--combinations", DEMO_COMBINATIONS, "--refine", "retrieval",
            "--baseline", str(mcap["train"])],
           call=score_call(ScoreSettings(files=(mcap["test"],), model=model, output=scored, force=True,
                                         report=report, combinations=DEMO_COMBINATIONS, refine="retrieval",
                                         baseline=(mcap["train"],))))
    regression = out / "report_regression"
    r.step("score-regression", "score the same with the paper's regression only",
           [regression / "report.md"], None, inputs=[model, mcap["test"]], code=UNLOC_CODE,
           cmd=[*unloc_cmd, "score", str(mcap["test"]), "--model", str(model), "--report", str(regression),
            "--combinations", DEMO_COMBINATIONS, "--refine", "none"],
           call=score_call(ScoreSettings(files=(mcap["test"],), model=model, report=regression,
                                         combinations=DEMO_COMBINATIONS, refine="none")))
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
    from unloc_stream.batch.baseline import RATIO_FLOOR_M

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
