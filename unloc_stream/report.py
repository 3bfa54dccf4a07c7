"""The scoring report: report.md (the paper's table layouts), report.json, PNG plots and TUM trajectories."""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from unloc_core.metrics import AXES, ErrorStats, PoseErrors, error_stats, pose_errors
from unloc_stream.errors import UnlocError


@dataclass(frozen=True)
class Track:
    """One combination's estimates with the truth at the same times (rows match)."""

    combination: str
    timestamps_ns: np.ndarray  # (N,) int64
    t_true: np.ndarray  # (N, 3)
    q_true: np.ndarray  # (N, 4) x, y, z, w
    t_est: np.ndarray  # (N, 3)
    q_est: np.ndarray  # (N, 4)
    sample_index: np.ndarray | None = None  # (N,) int64

    def errors(self) -> PoseErrors:
        """Per-sample errors of this track."""
        return pose_errors(self.t_true, self.q_true, self.t_est, self.q_est, self.timestamps_ns)


def format_tum_time(ns: int) -> str:
    """Nanoseconds as TUM seconds with all nine decimals, exact (no float rounding)."""
    sign = "-" if ns < 0 else ""
    ns = abs(int(ns))
    return f"{sign}{ns // 1_000_000_000}.{ns % 1_000_000_000:09d}"


def parse_tum_time(text: str) -> int:
    """TUM seconds (decimal text) to integer nanoseconds without float rounding."""
    s = text.strip()
    if "e" in s.lower():
        return round(float(s) * 1e9)
    sign = -1 if s.startswith("-") else 1
    s = s.lstrip("+-")
    whole, _, frac = s.partition(".")
    if not (whole or frac) or not (whole or "0").isdigit() or (frac and not frac.isdigit()):
        raise ValueError(f"not a time: {text!r}")
    frac = (frac + "000000000")[:9]
    return sign * (int(whole or "0") * 1_000_000_000 + int(frac))


def write_tum(path: Path, timestamps_ns: np.ndarray, positions: np.ndarray, quats_xyzw: np.ndarray) -> None:
    """Write `timestamp tx ty tz qx qy qz qw` lines (seconds, metres), the format evo reads."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for ns, p, q in zip(timestamps_ns, positions, quats_xyzw, strict=True):
        values = " ".join(format(float(v), ".17g") for v in (*p, *q))
        lines.append(f"{format_tum_time(int(ns))} {values}")
    Path(path).write_text("\n".join(lines) + "\n")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read a TUM trajectory: (timestamps_ns, positions (N, 3), quats xyzw (N, 4)); errors name the line."""
    path = Path(path)
    stamps: list[int] = []
    rows: list[list[float]] = []
    try:
        text = path.read_text()
    except OSError as exc:
        raise UnlocError(f"{path}: cannot read: {exc.strerror}") from exc
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise UnlocError(f"{path}:{lineno}: expected 8 values (t tx ty tz qx qy qz qw), got {len(parts)}")
        try:
            stamps.append(parse_tum_time(parts[0]))
            rows.append([float(v) for v in parts[1:]])
        except ValueError as exc:
            raise UnlocError(f"{path}:{lineno}: {exc}") from exc
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    return np.asarray(stamps, dtype=np.int64), arr[:, :3], arr[:, 3:]


def _fmt(value: float, digits: int = 2) -> str:
    return "-" if not math.isfinite(value) else f"{value:.{digits}f}"


def _pair(t: float, r: float) -> str:
    return f"{_fmt(t)}, {_fmt(r)}°"


def markdown(title: str, sequence: str, stats: dict[str, ErrorStats], meta: dict[str, object]) -> str:
    """report.md: the Tables I/II row (mean), medians, p95, the Apollo (RMSE) and Perth-WA (MAE) layouts."""
    names = list(stats)
    out = [f"# {title}", ""]
    for key, value in meta.items():
        text = "; ".join(map(str, value)) if isinstance(value, list | tuple) else str(value)
        out.append(f"- {key}: {text}")
    out += [
        "",
        "## Mean translation (m) and rotation (deg) error (layout of the paper's Tables I and II)",
        "",
    ]
    out.append("| Seq | " + " | ".join(names) + " |")
    out.append("|---" * (len(names) + 1) + "|")
    out.append(
        f"| {sequence} | "
        + " | ".join(_pair(stats[n].translation_m.mean, stats[n].rotation_deg.mean) for n in names)
        + " |"
    )
    out += ["", "## Per combination", ""]
    out.append(
        "| combination | samples | mean t (m) | median t (m) | p95 t (m) | mean r (°) | median r (°) | "
        "p95 r (°) | max t (m) | max r (°) |"
    )
    out.append("|---" * 10 + "|")
    for n in names:
        s = stats[n]
        t, r = s.translation_m, s.rotation_deg
        out.append(
            f"| {n} | {s.count} | {_fmt(t.mean, 3)} | {_fmt(t.median, 3)} | {_fmt(t.p95, 3)} | "
            f"{_fmt(r.mean, 3)} | {_fmt(r.median, 3)} | {_fmt(r.p95, 3)} | {_fmt(t.max, 3)} | "
            f"{_fmt(r.max, 3)} |"
        )
    axis_head = "| combination | Yaw | Roll | Pitch | Rot | X | Y | Z | Trans |"
    for label, attr, rot, trans in (
        (
            "RMSE per axis (layout of the paper's Apollo-SouthBay table; deg and m)",
            "rmse_axis",
            "rmse_rotation",
            "rmse_translation",
        ),
        (
            "Mean absolute error per axis (layout of the paper's Perth-WA table; deg and m)",
            "mae_axis",
            "mae_rotation",
            "mae_translation",
        ),
    ):
        out += ["", f"## {label}", "", axis_head, "|---" * 9 + "|"]
        for n in names:
            s = stats[n]
            ax = getattr(s, attr)
            cells = [f"{_fmt(ax[a], 3)}°" for a in AXES[3:]] + [f"{_fmt(getattr(s, rot), 3)}°"]
            cells += [_fmt(ax[a], 3) for a in AXES[:3]] + [_fmt(getattr(s, trans), 3)]
            out.append(f"| {n} | " + " | ".join(cells) + " |")
    out += [
        "",
        "## Files",
        "",
        "- `truth.tum`, `estimate_<combination>.tum`: TUM trajectories (`truth_<combination>.tum` where "
        "a combination has its own times); `evo_ape tum truth.tum estimate_fused.tum` gives the "
        "translation mean, median and RMSE above.",
        "- `trajectory_<combination>.png`, `error_time.png`, `error_cdf.png`: plots.",
        "",
    ]
    return "\n".join(out)


def _plot(out_dir: Path, tracks: dict[str, Track], errors: dict[str, PoseErrors]) -> list[str]:
    """Trajectory from above coloured by error, error over time and the error CDF; returns file names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files: list[str] = []
    for name, tr in tracks.items():
        fig, ax = plt.subplots(figsize=(7, 6))
        ax.plot(tr.t_true[:, 0], tr.t_true[:, 1], "-", color="0.4", lw=1.5, label="truth")
        sc = ax.scatter(
            tr.t_est[:, 0],
            tr.t_est[:, 1],
            c=errors[name].translation_m,
            s=10,
            cmap="viridis",
            label="estimate",
        )
        fig.colorbar(sc, ax=ax, label="translation error (m)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"{name}: trajectory from above")
        ax.legend(loc="best")
        fname = f"trajectory_{name}.png"
        fig.savefig(out_dir / fname, dpi=100, bbox_inches="tight")
        plt.close(fig)
        files.append(fname)

    fig, (ax_t, ax_r) = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    t0 = min(int(tr.timestamps_ns[0]) for tr in tracks.values() if len(tr.timestamps_ns))
    for name, err in errors.items():
        secs = (err.timestamps_ns - t0) / 1e9
        ax_t.plot(secs, err.translation_m, lw=1, label=name)
        ax_r.plot(secs, err.rotation_deg, lw=1, label=name)
    ax_t.set_ylabel("translation error (m)")
    ax_r.set_ylabel("rotation error (deg)")
    ax_r.set_xlabel("time since start (s)")
    ax_t.legend(loc="upper right", fontsize="small")
    fig.savefig(out_dir / "error_time.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    files.append("error_time.png")

    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(10, 4))
    for name, err in errors.items():
        for ax, values in ((ax_t, err.translation_m), (ax_r, err.rotation_deg)):
            v = np.sort(values)
            ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=name)
    ax_t.set_xlabel("translation error (m)")
    ax_r.set_xlabel("rotation error (deg)")
    for ax in (ax_t, ax_r):
        ax.set_ylabel("fraction of samples")
        ax.grid(True, alpha=0.3)
    ax_r.legend(loc="lower right", fontsize="small")
    fig.savefig(out_dir / "error_cdf.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    files.append("error_cdf.png")
    return files


def baseline_markdown(stats: dict[str, ErrorStats], baseline: dict[str, ErrorStats]) -> str:
    """The model beside the place-recognition baseline on the same samples, with their ratio."""
    from unloc_stream.baseline import RATIO_FLOOR_M, ratio

    out = ["## Against the place-recognition baseline (the same samples)", "",
           "Each sample placed at the pose of its most similar database sample by a classical descriptor "
           "(Scan Context for LiDAR, a polar descriptor for radar, a grey thumbnail for cameras; several "
           f"sensors: summed standardised similarities). Ratio: model / max(baseline, {RATIO_FLOOR_M} m).",
           "", "| combination | model mean t (m) | baseline mean t (m) | ratio | model mean r (°) | "
           "baseline mean r (°) |", "|---" * 6 + "|"]
    for n, s in stats.items():
        if n not in baseline:
            continue
        b = baseline[n]
        out.append(f"| {n} | {_fmt(s.translation_m.mean, 3)} | {_fmt(b.translation_m.mean, 3)} | "
                   f"{_fmt(ratio(s.translation_m.mean, b.translation_m.mean), 2)} | "
                   f"{_fmt(s.rotation_deg.mean, 3)} | {_fmt(b.rotation_deg.mean, 3)} |")
    return "\n".join(out) + "\n"


def build_report(tracks: dict[str, Track]) -> dict[str, ErrorStats]:
    """Statistics per combination; UnlocError when a combination has no samples."""
    out: dict[str, ErrorStats] = {}
    for name, tr in tracks.items():
        if len(tr.timestamps_ns) == 0:
            raise UnlocError(f"combination {name}: no estimates to score")
        out[name] = error_stats(tr.errors())
    return out


def check_report_dir(out_dir: Path) -> None:
    """UnlocError unless `out_dir` can take a report: new (in a folder that exists or can be made, and
    is writable) or an earlier unloc report, which is replaced. Checked before any work."""
    import os

    if out_dir.exists() and (
        not out_dir.is_dir() or (any(out_dir.iterdir()) and not (out_dir / "report.json").exists())
    ):
        raise UnlocError(f"{out_dir}: exists and is not an unloc report directory; refusing to overwrite")
    parent = out_dir.parent
    while not parent.exists() and parent != parent.parent:  # the folders write_report would make
        parent = parent.parent
    if not parent.is_dir():
        raise UnlocError(f"{out_dir}: cannot write: {parent} is not a directory")
    try:  # a real try: permission bits do not tell (root, /proc, read-only mounts)
        os.rmdir(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".probe", dir=parent))
    except OSError as exc:
        raise UnlocError(f"{out_dir}: cannot write in {parent}: {exc.strerror}") from None


def write_report(
    out_dir: Path,
    tracks: dict[str, Track],
    sequence: str,
    meta: dict[str, object] | None = None,
    title: str = "UnLoc scoring report",
    plots: bool = True,
    baseline: dict[str, Track] | None = None,
) -> dict[str, ErrorStats]:
    """Write report.md, report.json, the plots and TUM files into out_dir, all at once (temp dir + rename).
    `baseline`: the place-recognition baseline's tracks, reported beside the model's with the ratio."""
    out_dir = Path(out_dir)
    if not tracks:
        raise UnlocError(f"{out_dir}: nothing to report (no estimates)")
    check_report_dir(out_dir)
    meta = dict(meta or {})
    stats = build_report(tracks)
    errors = {n: tr.errors() for n, tr in tracks.items()}
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".partial", dir=out_dir.parent))
    try:
        truth_src = max(tracks.values(), key=lambda tr: len(tr.timestamps_ns))
        write_tum(tmp / "truth.tum", truth_src.timestamps_ns, truth_src.t_true, truth_src.q_true)
        tum_files = ["truth.tum"]
        truth_times = set(truth_src.timestamps_ns.tolist())
        for name, tr in tracks.items():
            write_tum(tmp / f"estimate_{name}.tum", tr.timestamps_ns, tr.t_est, tr.q_est)
            tum_files.append(f"estimate_{name}.tum")
            if not truth_times.issuperset(tr.timestamps_ns.tolist()):
                write_tum(tmp / f"truth_{name}.tum", tr.timestamps_ns, tr.t_true, tr.q_true)
                tum_files.append(f"truth_{name}.tum")
        files = _plot(tmp, tracks, errors) if plots else []
        doc = {
            "title": title,
            "sequence": sequence,
            "meta": {
                k: (v if isinstance(v, int | float | str | bool | list | dict) or v is None else str(v))
                for k, v in meta.items()
            },
            "combinations": {n: s.to_dict() for n, s in stats.items()},
            "files": ["report.md", "report.json", *tum_files, *files],
        }
        if baseline:
            from unloc_stream.baseline import ratio

            bstats = build_report(baseline)
            doc["baseline"] = {n: {**b.to_dict(), "ratio_translation": ratio(
                stats[n].translation_m.mean, b.translation_m.mean) if n in stats else None}
                for n, b in bstats.items()}
        (tmp / "report.json").write_text(json.dumps(doc, indent=2) + "\n")
        text = markdown(title, sequence, stats, meta)
        if baseline:
            text += "\n" + baseline_markdown(stats, build_report(baseline))
        (tmp / "report.md").write_text(text)
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return stats
