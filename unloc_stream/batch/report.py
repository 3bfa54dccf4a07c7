"""The scoring report: report.md (the paper's table layouts), report.json, PNG plots and TUM trajectories."""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from unloc_core.metrics import AXES, ErrorStats, PoseErrors, error_stats, pose_errors
from unloc_stream import topics
from unloc_stream.errors import FormatError, InputError, OutputError, UnlocError, os_reason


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
        raise InputError(f"{path}: cannot read: {exc.strerror}") from exc
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise FormatError(f"{path}:{lineno}: expected 8 values (t tx ty tz qx qy qz qw), "
                              f"got {len(parts)}")
        try:
            stamps.append(parse_tum_time(parts[0]))
            rows.append([float(v) for v in parts[1:]])
        except ValueError as exc:
            raise FormatError(f"{path}:{lineno}: {exc}") from exc
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    return np.asarray(stamps, dtype=np.int64), arr[:, :3], arr[:, 3:]


def _fmt(value: float, digits: int = 2) -> str:
    return "-" if not math.isfinite(value) else f"{value:.{digits}f}"


def _pair(t: float, r: float) -> str:
    return f"{_fmt(t)}, {_fmt(r)}°"


def sequence_row(sequence: str, stats: dict[str, ErrorStats], names: list[str]) -> str:
    """One row of the Tables I/II layout: the sequence, then `mean t, mean r` of each named combination
    (`–` where the sequence has none of it)."""
    cells = [_pair(stats[n].translation_m.mean, stats[n].rotation_deg.mean) if n in stats else "–"
             for n in names]
    return f"| {sequence} | " + " | ".join(cells) + " |"


def fused_combination(names: list[str] | tuple[str, ...]) -> str | None:
    """The combination that fuses the most sensors: `fused` (unloc score without --ablation, the live
    worker), `all` (--ablation), else the one of the most `+`-joined sensors; None for single sensors."""
    for name in ("fused", "all"):
        if name in names:
            return name
    joined = [n for n in names if "+" in n]
    return max(joined, key=lambda n: n.count("+")) if joined else None


def markdown(title: str, sequence: str, stats: dict[str, ErrorStats], meta: dict[str, object],
             truth_files: dict[str, str] | None = None, plots: bool = True) -> str:
    """report.md: the Tables I/II row (mean), medians, p95, RMSE, the Apollo (RMSE) and Perth-WA (MAE)
    layouts. `truth_files` names the TUM truth of each combination (truth.tum where not named); `plots`:
    whether the PNG plots were written (they are named only then)."""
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
    out.append(sequence_row(sequence, stats, names))
    out += ["", "## Per combination", "", *combination_table(stats)]
    out += ["", "t: the distance between estimated and true position; r: the angle of the rotation between "
            "them. RMSE t is the root mean square of that distance (report.json "
            "`translation_m.rmse`, what `evo_ape` calls the translation RMSE)."]
    axis_head = "| combination | Yaw | Roll | Pitch | Rot | X | Y | Z | Trans |"
    for label, attr, rot, trans, key in (
        (
            "RMSE per axis (layout of the paper's Apollo-SouthBay table; deg and m)",
            "rmse_axis",
            "rmse_rotation",
            "rmse_translation",
            "rmse_per_axis_mean",
        ),
        (
            "Mean absolute error per axis (layout of the paper's Perth-WA table; deg and m)",
            "mae_axis",
            "mae_rotation",
            "mae_translation",
            "mae_per_axis_mean",
        ),
    ):
        what = "RMSE" if key.startswith("rmse") else "MAE"
        out += ["", f"## {label}", "",
                f"Rot and Trans are the mean of the three axes' {what} (report.json `{key}_deg`, "
                f"`{key}_m`), as the paper's table has them; not the {what} of the rotation angle or of "
                "the translation distance, which the per-combination table gives.", "",
                axis_head, "|---" * 9 + "|"]
        for n in names:
            s = stats[n]
            ax = getattr(s, attr)
            cells = [f"{_fmt(ax[a], 3)}°" for a in AXES[3:]] + [f"{_fmt(getattr(s, rot), 3)}°"]
            cells += [_fmt(ax[a], 3) for a in AXES[:3]] + [_fmt(getattr(s, trans), 3)]
            out.append(f"| {n} | " + " | ".join(cells) + " |")
    example = fused_combination(names) or names[0]
    truth = (truth_files or {}).get(example, "truth.tum")
    out += [
        "",
        "## Files",
        "",
        "- `truth.tum`, `estimate_<combination>.tum`: TUM trajectories (`truth_<combination>.tum` where "
        f"a combination has its own times); `evo_ape tum {truth} estimate_{example}.tum` gives the "
        f"translation mean, median and RMSE of {example} above.",
        *(["- `trajectory_<combination>.png` (from above, one colour scale for every combination), "
           "`error_time.png`, `error_cdf.png`: plots."] if plots else []),
        "",
    ]
    return "\n".join(out)


def combination_table(stats: dict[str, ErrorStats]) -> list[str]:
    """The markdown table of every combination's count, mean, median, p95, RMSE and max errors."""
    out = ["| combination | samples | mean t (m) | median t (m) | p95 t (m) | RMSE t (m) | max t (m) | "
           "mean r (°) | median r (°) | p95 r (°) | RMSE r (°) | max r (°) |", "|---" * 12 + "|"]
    for n, s in stats.items():
        t, r = s.translation_m, s.rotation_deg
        out.append(
            f"| {n} | {s.count} | {_fmt(t.mean, 3)} | {_fmt(t.median, 3)} | {_fmt(t.p95, 3)} | "
            f"{_fmt(t.rmse, 3)} | {_fmt(t.max, 3)} | {_fmt(r.mean, 3)} | {_fmt(r.median, 3)} | "
            f"{_fmt(r.p95, 3)} | {_fmt(r.rmse, 3)} | {_fmt(r.max, 3)} |"
        )
    return out


def combination_json(s: ErrorStats) -> dict[str, object]:
    """One combination's figures in report.json. `translation_m.rmse` is the RMSE of the translation
    distance; `rmse_per_axis_mean_m` the mean of the x, y, z RMSE (the Apollo table's Trans column),
    and likewise for rotation and for the MAE (the Perth-WA table's)."""
    return {
        "count": s.count,
        "translation_m": s.translation_m.to_dict(),
        "rotation_deg": s.rotation_deg.to_dict(),
        "rmse_axis": dict(s.rmse_axis),
        "mae_axis": dict(s.mae_axis),
        "rmse_per_axis_mean_m": s.rmse_translation,
        "rmse_per_axis_mean_deg": s.rmse_rotation,
        "mae_per_axis_mean_m": s.mae_translation,
        "mae_per_axis_mean_deg": s.mae_rotation,
    }


@dataclass(frozen=True)
class MapView:
    """How a trajectory is drawn from above: which world axis goes to the right and which up (indices
    into a position), their names, the origin (m) subtracted from each so ticks are plain metres, and
    the map's own origin along them (a REP-103 map's UTM grid corner), which the labels add back."""

    right: int
    up: int
    right_name: str
    up_name: str
    origin: tuple[float, float] = (0.0, 0.0)  # (right, up)
    offset: tuple[float, float] = (0.0, 0.0)  # (right, up): the map origin, in the labels only

    def xy(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Plot coordinates of (N, 3) world positions: metres to the right and up from the origin."""
        return positions[:, self.right] - self.origin[0], positions[:, self.up] - self.origin[1]

    def labels(self) -> tuple[str, str]:
        """Axis labels that say the origin subtracted (in the named coordinate: easting, not map x)."""
        right, up = (o + d for o, d in zip(self.origin, self.offset, strict=True))
        return (f"{self.right_name} − {right:.0f} (m)", f"{self.up_name} − {up:.0f} (m)")


def map_view(world_frame: str | None, positions: np.ndarray | None = None,
             map_origin: tuple[float, float] = (0.0, 0.0)) -> MapView:
    """East (or what stands for it) to the right and north (or ahead) up, for the file's world frame
    (metadata `dataset.world_frame`). A REP-103 map (`map: ...`, z up) has x to the right and y up:
    easting and northing where it is ENU with a grid-corner origin (`map_origin`, frames metadata
    `map_origin_x`/`_y`, added back in the labels), x east/y north for a source's local ENU map, x/y
    forward/left at the start for a drive's own. Files converted before: Oxford's UTM world is x
    northing, y easting, z down, so y goes to the right and x up; any other z-down frame (x forward,
    y right) likewise; a z-up frame (or one not named) x to the right and y up. All are views from
    above, not mirrored. The origin is the first of `positions` rounded to the metre."""
    text = (world_frame or "").lower()
    offset = (0.0, 0.0)
    if text.startswith(f"{topics.WORLD_FRAME}:"):
        if "x forward" in text:
            view = MapView(0, 1, "map x (forward at the start)", "map y (left at the start)")
        elif "no geographic origin" in text:
            view = MapView(0, 1, "map x east", "map y north")
        else:
            view = MapView(0, 1, "easting", "northing")
            offset = (float(map_origin[0]), float(map_origin[1]))
    elif "x northing" in text and "y easting" in text:
        view = MapView(1, 0, "easting", "northing")
    elif "z down" in text:
        view = MapView(1, 0, "world y (right)", "world x (forward)")
    else:
        view = MapView(0, 1, "world x", "world y")
    origin = (0.0, 0.0)
    if positions is not None and len(positions):
        first = np.asarray(positions, dtype=np.float64)[0]
        origin = (float(np.round(first[view.right])), float(np.round(first[view.up])))
    return MapView(view.right, view.up, view.right_name, view.up_name, origin, offset)


FUSED_STYLE = {"color": "black", "lw": 2.2, "zorder": 10}
OTHER_STYLE = {"lw": 0.9, "alpha": 0.8, "zorder": 2}


def figures(tracks: dict[str, Track], errors: dict[str, PoseErrors], world_frame: str | None = None,
            map_origin: tuple[float, float] = (0.0, 0.0)) -> dict[str, Any]:
    """The report's matplotlib figures by file name: a trajectory from above per combination (one
    colour scale for all), the errors over time and their CDF (the fused combination drawn on top in
    black, the legend beside the axes). The caller saves and closes them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize

    out: dict[str, Any] = {}
    longest = max(tracks.values(), key=lambda tr: len(tr.timestamps_ns))
    view = map_view(world_frame, longest.t_true, map_origin)
    top = max(float(np.max(e.translation_m)) for e in errors.values() if len(e))
    norm = Normalize(vmin=0.0, vmax=top if top > 0 else 1.0)
    cmap = matplotlib.colormaps["viridis"]
    for name, tr in tracks.items():
        err = errors[name].translation_m
        tx, ty = view.xy(tr.t_true)
        ex, ey = view.xy(tr.t_est)
        span_x = float(np.ptp(np.concatenate([tx, ex]))) + 10.0
        span_y = float(np.ptp(np.concatenate([ty, ey]))) + 10.0
        fig, ax = plt.subplots(figsize=(9.0, float(np.clip(7.5 * span_y / span_x, 3.8, 8.0)) + 1.2),
                               layout="constrained")
        ax.plot(tx, ty, "-", color="0.75", lw=4.0, solid_capstyle="round", zorder=1, label="truth")
        ax.plot(tx, ty, ".", color="0.3", ms=3, zorder=2, label="truth at each estimate")
        links = LineCollection(np.stack([np.stack([tx, ty], 1), np.stack([ex, ey], 1)], 1),
                               colors=cmap(norm(err)), linewidths=1.0, alpha=0.85, zorder=3,
                               label="estimate to its truth")
        ax.add_collection(links)
        sc = ax.scatter(ex, ey, c=err, cmap=cmap, norm=norm, s=16, zorder=4, edgecolors="none",
                        label="estimate")
        ax.plot(tx[:1], ty[:1], "o", ms=10, mfc="white", mec="black", mew=1.5, zorder=5, label="start")
        ax.plot(tx[-1:], ty[-1:], "s", ms=9, color="black", zorder=5, label="end")
        fig.colorbar(sc, ax=ax, label="translation error (m),\nthe same scale in every trajectory plot")
        xlabel, ylabel = view.labels()
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        ax.set_title(f"{name}: trajectory from above, mean error {float(np.mean(err)):.1f} m")
        ax.legend(loc="best", fontsize="small")
        out[f"trajectory_{file_label(name)}.png"] = fig

    fused = fused_combination(list(errors))
    order = [n for n in errors if n != fused] + ([fused] if fused else [])  # the fused line drawn last

    def legend(ax: Any, anchor: tuple[float, float]) -> None:
        """Beside the axes, the fused combination first."""
        handles, labels = ax.get_legend_handles_labels()
        pairs = sorted(zip(labels, handles, strict=True), key=lambda p: p[0] != fused)
        ax.legend([h for _, h in pairs], [lb for lb, _ in pairs], loc="upper left",
                  bbox_to_anchor=anchor, fontsize="small", title="combination")

    t0 = min(int(tr.timestamps_ns[0]) for tr in tracks.values() if len(tr.timestamps_ns))
    fig, (ax_t, ax_r) = plt.subplots(2, 1, figsize=(10, 6), sharex=True, layout="constrained")
    for name in order:
        err = errors[name]
        secs = (err.timestamps_ns - t0) / 1e9
        style = FUSED_STYLE if name == fused else OTHER_STYLE
        ax_t.plot(secs, err.translation_m, label=name, **style)
        ax_r.plot(secs, err.rotation_deg, label=name, **style)
    ax_t.set_ylabel("translation error (m)")
    ax_r.set_ylabel("rotation error (deg)")
    ax_r.set_xlabel("time since start (s)")
    for ax in (ax_t, ax_r):
        ax.grid(True, alpha=0.3)
    legend(ax_t, (1.01, 1.0))
    out["error_time.png"] = fig

    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(11, 4), layout="constrained")
    for name in order:
        err = errors[name]
        style = FUSED_STYLE if name == fused else OTHER_STYLE
        for ax, values in ((ax_t, err.translation_m), (ax_r, err.rotation_deg)):
            v = np.sort(values)
            ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", label=name, **style)
    ax_t.set_xlabel("translation error (m)")
    ax_r.set_xlabel("rotation error (deg)")
    for ax in (ax_t, ax_r):
        ax.set_ylabel("fraction of samples")
        ax.grid(True, alpha=0.3)
    legend(ax_r, (1.02, 1.0))
    out["error_cdf.png"] = fig
    return out


def _plot(out_dir: Path, tracks: dict[str, Track], errors: dict[str, PoseErrors],
          world_frame: str | None = None, map_origin: tuple[float, float] = (0.0, 0.0)) -> list[str]:
    """Write the figures as PNG; returns the file names."""
    import matplotlib.pyplot as plt

    files: list[str] = []
    for fname, fig in figures(tracks, errors, world_frame, map_origin).items():
        fig.savefig(out_dir / fname, dpi=100, bbox_inches="tight")
        plt.close(fig)
        files.append(fname)
    return files


def file_label(name: str) -> str:
    """A combination's name as part of a file name: the name itself where it is plain (`L1+C1`, `fused`),
    else its letters, digits and `+-_.` with a short hash of the whole, at most 80 characters: a recorded
    worker's name may hold `/` (which named folders outside the report) or be too long for a file."""
    import hashlib
    import re

    plain = re.sub(r"[^A-Za-z0-9+._-]", "_", name).strip(".") or "_"
    if plain == name and len(name) <= 80:
        return name
    return f"{plain[:64]}-{hashlib.sha256(name.encode()).hexdigest()[:12]}"


def baseline_markdown(stats: dict[str, ErrorStats], baseline: dict[str, ErrorStats]) -> str:
    """The model beside the place-recognition baseline on the same samples, with their ratio."""
    from unloc_stream.batch.baseline import RATIO_FLOOR_M, ratio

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
        raise OutputError(f"{out_dir}: exists and is not an unloc report directory; refusing to overwrite")
    parent = out_dir.parent
    while not parent.exists() and parent != parent.parent:  # the folders write_report would make
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{out_dir}: cannot write: {parent} is not a directory")
    try:  # a real try: permission bits do not tell (root, /proc, read-only mounts)
        os.rmdir(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".probe", dir=parent))
    except OSError as exc:
        raise OutputError(f"{out_dir}: cannot write in {parent}: {exc.strerror}") from None


def replace_dir(new: Path, target: Path) -> None:
    """Put the finished folder `new` where `target` is: an earlier `target` is moved aside first and removed
    after, so the folder is at no time half old, half new."""
    if target.exists():
        old = target.with_name(f".{target.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        target.rename(old)
        new.rename(target)
        shutil.rmtree(old, ignore_errors=True)
    else:
        new.rename(target)


def write_report(
    out_dir: Path,
    tracks: dict[str, Track],
    sequence: str,
    meta: dict[str, object] | None = None,
    title: str = "UnLoc scoring report",
    plots: bool = True,
    world_frame: str | None = None,
    baseline: dict[str, Track] | None = None,
    map_origin: tuple[float, float] = (0.0, 0.0),
) -> dict[str, ErrorStats]:
    """Write report.md, report.json, the plots and TUM files into out_dir, all at once (temp dir + rename).
    `world_frame` (the file's metadata `dataset.world_frame`) decides how the trajectories are drawn,
    `map_origin` (its `frames` metadata `map_origin_x`/`_y`) what the map's easting/northing labels add;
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
        own_truth: dict[str, str] = {}
        truth_times = set(truth_src.timestamps_ns.tolist())
        for name, tr in tracks.items():
            label = file_label(name)
            write_tum(tmp / f"estimate_{label}.tum", tr.timestamps_ns, tr.t_est, tr.q_est)
            tum_files.append(f"estimate_{label}.tum")
            if not truth_times.issuperset(tr.timestamps_ns.tolist()):
                write_tum(tmp / f"truth_{label}.tum", tr.timestamps_ns, tr.t_true, tr.q_true)
                tum_files.append(f"truth_{label}.tum")
                own_truth[name] = f"truth_{label}.tum"
        files = _plot(tmp, tracks, errors, world_frame, map_origin) if plots else []
        doc = {
            "title": title,
            "sequence": sequence,
            "meta": {
                k: (v if isinstance(v, int | float | str | bool | list | dict) or v is None else str(v))
                for k, v in meta.items()
            },
            "combinations": {n: combination_json(s) for n, s in stats.items()},
            "files": ["report.md", "report.json", *tum_files, *files],
        }
        if baseline:
            from unloc_stream.batch.baseline import ratio

            bstats = build_report(baseline)
            doc["baseline"] = {n: {**combination_json(b), "ratio_translation": ratio(
                stats[n].translation_m.mean, b.translation_m.mean) if n in stats else None}
                for n, b in bstats.items()}
        (tmp / "report.json").write_text(json.dumps(doc, indent=2) + "\n")
        text = markdown(title, sequence, stats, meta, own_truth, bool(files))
        if baseline:
            text += "\n" + baseline_markdown(stats, build_report(baseline))
        (tmp / "report.md").write_text(text)
        replace_dir(tmp, out_dir)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError | RuntimeError):  # a full disk, a file-size limit (matplotlib, numpy)
            raise OutputError(f"{out_dir}: cannot write the report: {os_reason(exc)}; "
                             f"nothing written") from None
        raise
    return stats
