"""Benchmark `unloc convert` against `cp -r` of the same input folder, in one run.

Writes a sequence of the given length in the Oxford Radar RobotCar layout (realistic frame sizes: 400 × 3779
radar, 1080-column HDL-32E scans, 1280 × 960 stereo and 1024 × 1024 mono Bayer images, 50 Hz INS), copies
it with `cp -r`, converts it, and prints the output MB/s, the ratio to the copy, the real-time factor, the
peak resident memory of the converter and its CPU time (all its processes together), with the real-time
factor that CPU time allows at most on this machine's cores however the work is spread. The camera images have
natural-image statistics by default (`--camera-texture scene`): their PNGs decode as slowly as real
photographs do, 2-3x slower than the barely compressible gratings of the test fixtures.
`--dataset kitti|apollo` writes 120,000-point HDL-64 scans at 10 Hz in that layout instead, and
`--source` benchmarks an existing folder of `--dataset`'s layout (your own download). `--cold` reads the
input from disk each time (its pages dropped from the cache), as a fresh download is read.

    .venv/bin/python tools/bench/convert.py --seconds 10 --jobs 0,2
    .venv/bin/python tools/bench/convert.py --seconds 10 --rounds 3        # median and range of 3 rounds
    .venv/bin/python tools/bench/convert.py --dataset kitti --seconds 50     # HDL-64 scans at 10 Hz
    .venv/bin/python tools/bench/convert.py --seconds 10 --cold --rounds 3  # input read from disk
    .venv/bin/python tools/bench/convert.py --source ~/data/2019-01-10-14-36-48-radar-oxford-10k --jobs auto,1
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tools.bench.host import StealMeter, steal_text  # noqa: E402
from tools.fixtures.oxford_sequence import CAMERA_TEXTURES, write_oxford_sequence  # noqa: E402

SENSORS = (
    "radar",
    "velodyne_left",
    "velodyne_right",
    "stereo",
    "mono_left",
    "mono_right",
    "mono_rear",
    "lms_front",
    "lms_rear",
)


def folder_bytes(path: Path) -> int:
    """Total size of the files under `path`."""
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


HDL64_POINTS = 120_000
"""Points of one KITTI or Apollo HDL-64 scan (KITTI's average is about 120k)."""


def generate_lidar(work: Path, dataset: str, seconds: float, points: int) -> Path:
    """A KITTI sequence or an Apollo session of 10 Hz scans; the folder to convert."""
    frames = max(2, round(seconds * 10))
    if dataset == "kitti":
        from tools.fixtures.kitti import write_kitti_sequence

        return write_kitti_sequence(work / "kitti", frames=frames, points=points).root
    from tools.fixtures.apollo import write_apollo_session

    return write_apollo_session(work / "apollo", frames=frames, points=points).root


def drive_seconds(path: Path) -> float:
    """The drive's length: the span of the message times in the converted file's statistics."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    return (stats.message_end_time - stats.message_start_time) / 1e9


def evict(folder: Path) -> None:
    """Drop the folder's files from the page cache (synced first), as if read from disk the first time."""
    subprocess.run(["sync"], check=False)
    for path in folder.rglob("*"):
        if path.is_file():
            fd = os.open(path, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


def copy_time(seq: Path, dest: Path) -> float:
    """Seconds to `cp -r` the folder (synced before and after); the copy is removed again."""
    subprocess.run(["sync"], check=False)
    t0 = time.monotonic()
    subprocess.run(["cp", "-r", str(seq), str(dest)], check=True)
    subprocess.run(["sync"], check=False)
    elapsed = time.monotonic() - t0
    shutil.rmtree(dest)
    return elapsed


def spread(values: tuple[float, ...], unit: str) -> str:
    """`median [low-high]` of a few figures."""
    ordered = sorted(values)
    return f"{statistics.median(ordered):.2f}{unit} [{ordered[0]:.2f}-{ordered[-1]:.2f}]"


def _tree_rss_kib(pid: int) -> int:
    """Resident memory of a process and all its descendants, from /proc (KiB)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            for line in Path(f"/proc/{p}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
            for task in Path(f"/proc/{p}/task").iterdir():
                todo.extend(int(c) for c in (task / "children").read_text().split())
        except (FileNotFoundError, ProcessLookupError, PermissionError):
            continue
    return total


def run_with_peak_rss(cmd: list[str]) -> tuple[float, int, float, subprocess.CompletedProcess]:
    """Run `cmd`; wall seconds, the peak summed RSS of its process tree (KiB), the CPU seconds (user +
    system) of the whole tree (descendants count once reaped, as the converter reaps its decoders), the
    result."""
    peak = 0
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    done = threading.Event()

    def sample() -> None:
        nonlocal peak
        while not done.wait(0.05):
            peak = max(peak, _tree_rss_kib(proc.pid))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    out, err = proc.communicate()
    elapsed = time.monotonic() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime
    done.set()
    sampler.join()
    return elapsed, peak, cpu, subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def main(argv: list[str] | None = None) -> int:
    """Generate, copy, convert, report."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the generated drive")
    parser.add_argument(
        "--dataset",
        default="oxford",
        choices=("oxford", "kitti", "apollo"),
        help="layout to generate: Oxford (every sensor), or KITTI / Apollo HDL-64 scans at 10 Hz",
    )
    parser.add_argument(
        "--jobs",
        default="auto",
        help="converter decoder processes; a comma list (0,2) converts once per value; "
        "auto: the converter's default for the dataset",
    )
    parser.add_argument(
        "--compression", default="none", choices=("zstd", "lz4", "none"), help="as in unloc convert"
    )
    parser.add_argument(
        "--small", action="store_true", help="64×64 images and 96-column scans (a quick check)"
    )
    parser.add_argument("--workdir", type=Path, default=None, help="where to write (default: a temp folder)")
    parser.add_argument("--keep", action="store_true", help="keep the generated folder and the output")
    parser.add_argument(
        "--sensors",
        default=",".join(SENSORS),
        help="comma-separated Oxford sensors to generate (default: all)",
    )
    parser.add_argument(
        "--camera-texture",
        default="scene",
        choices=CAMERA_TEXTURES,
        help="camera images: a scene with natural-image statistics (default) or the fixtures' gratings",
    )
    parser.add_argument(
        "--source", type=Path, default=None, help="convert this sequence folder, not a generated one"
    )
    parser.add_argument(
        "--cold",
        action="store_true",
        help="drop the input's files from the page cache before the copy and before each conversion: "
        "both read from disk, as from a fresh download",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="copy and convert this many times, alternating, and print the median and range "
        "(the figures of a shared machine move between runs)",
    )
    args = parser.parse_args(argv)

    if args.workdir is not None:
        Path(args.workdir).mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="unloc-bench-", dir=args.workdir))
    try:
        if args.source is not None:
            seq = args.source.resolve()
            in_bytes = folder_bytes(seq)
            print(f"source: {in_bytes / 1e6:.1f} MB ({seq})")
        elif args.dataset != "oxford":
            t0 = time.monotonic()
            seq = generate_lidar(work, args.dataset, args.seconds, 500 if args.small else HDL64_POINTS)
            in_bytes = folder_bytes(seq)
            print(
                f"generated {args.seconds:g} s {args.dataset} drive: {in_bytes / 1e6:.1f} MB in "
                f"{time.monotonic() - t0:.1f} s ({seq})"
            )
        else:
            seq = work / "2019-01-10-14-36-48-radar-oxford-10k"
            t0 = time.monotonic()
            size = (64, 64) if args.small else (960, 1280)
            # Bumblebee XB3 stereo 1280 × 960, Grasshopper2 mono 1024 × 1024.
            write_oxford_sequence(
                seq,
                duration_s=args.seconds,
                sensors=tuple(args.sensors.split(",")),
                image_size=size,
                mono_size=(64, 64) if args.small else (1024, 1024),
                velodyne_columns=96 if args.small else 1080,
                lms_points=541,
                camera_texture=args.camera_texture,
            )
            gen_s = time.monotonic() - t0
            in_bytes = folder_bytes(seq)
            print(
                f"generated {args.seconds:g} s drive ({args.camera_texture} camera images): "
                f"{in_bytes / 1e6:.1f} MB in {gen_s:.1f} s ({seq})"
            )

        generated_oxford = args.source is None and args.dataset == "oxford"
        cores = os.cpu_count() or 1
        runs: dict[str, list[tuple[float, float, float, int, float]]] = {}
        for rnd in range(1, args.rounds + 1):
            if args.rounds > 1:
                print(f"round {rnd} of {args.rounds}")
            if args.cold:
                evict(seq)
            cp_s = copy_time(seq, work / "copy")
            cp_mb_s = in_bytes / 1e6 / cp_s
            print(f"cp -r:    {in_bytes / 1e6:.1f} MB in {cp_s:.2f} s = {cp_mb_s:.1f} MB/s")
            for jobs in args.jobs.split(","):
                out = work / "drive.mcap"
                out.unlink(missing_ok=True)
                cmd = [
                    sys.executable,
                    "-m",
                    "unloc_stream",
                    "convert",
                    args.dataset,
                    str(seq),
                    "-o",
                    str(out),
                    *([] if jobs == "auto" else ["--jobs", jobs]),
                    "--compression",
                    args.compression,
                    "--quiet",
                ]
                if args.cold:
                    evict(seq)
                steal = StealMeter()
                conv_s, peak_kib, cpu_s, res = run_with_peak_rss(cmd)
                stolen = steal.share()
                if res.returncode != 0:
                    print(res.stderr, file=sys.stderr)
                    return res.returncode
                out_bytes = out.stat().st_size
                seconds = args.seconds if generated_oxford else drive_seconds(out)
                out_mb_s = out_bytes / 1e6 / conv_s
                print(
                    f"convert (jobs {jobs}, {args.compression}): {out_bytes / 1e6:.1f} MB in "
                    f"{conv_s:.2f} s = {out_mb_s:.1f} MB/s output ({in_bytes / 1e6 / conv_s:.1f} MB/s input)"
                )
                print(
                    f"  ratio to cp -r (output MB/s / copy MB/s): {out_mb_s / cp_mb_s:.2f}   "
                    f"(copy time / convert time: {cp_s / conv_s:.2f})"
                )
                print(
                    f"  real-time factor: {seconds / conv_s:.1f}x ({seconds:.1f} s of drive)   "
                    f"peak RSS (all processes): {peak_kib / 1024:.0f} MiB"
                )
                per_s = cpu_s / seconds
                print(
                    f"  CPU (all processes): {cpu_s:.1f} s = {per_s:.2f} core-s per second of drive, "
                    f"so at most {cores / per_s:.1f}x real time on {cores} cores; {steal_text(stolen)}"
                )
                runs.setdefault(jobs, []).append(
                    (conv_s, out_mb_s / cp_mb_s, seconds / conv_s, peak_kib, per_s)
                )
        if args.rounds > 1:
            print(f"over {args.rounds} rounds (each ratio against the copy of its own round): median [range]")
            for jobs, rows in runs.items():
                walls, ratios, rts, peaks, per_s = zip(*rows, strict=True)
                print(
                    f"  jobs {jobs}: convert {spread(walls, 's')}  ratio to cp -r {spread(ratios, '')}  "
                    f"real time {spread(rts, 'x')}  peak RSS {max(peaks) / 1024:.0f} MiB  "
                    f"core-s per second of drive {spread(per_s, '')}"
                )
        print(f"load average: {os.getloadavg()[0]:.1f} on {cores} cores")
        if args.keep:
            print(f"kept {work}")
        return 0
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
