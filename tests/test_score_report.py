"""The report directory: TUM round trip, JSON figures equal to the metrics, plots present, atomic write."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from unloc_core.metrics import error_stats, pose_errors
from unloc_stream.batch.report import (
    Track,
    figures,
    format_tum_time,
    map_view,
    parse_tum_time,
    read_tum,
    write_report,
    write_tum,
)
from unloc_stream.errors import UnlocError

OXFORD_WORLD = "UTM: x northing, y easting, z down"


def _track(name: str, n: int = 30, noise: float = 0.5, seed: int = 0) -> Track:
    rng = np.random.default_rng(seed)
    stamps = 1_547_131_046_353_776_123 + np.arange(n, dtype=np.int64) * 250_000_000
    t_true = np.stack([np.linspace(0, 50, n), np.sin(np.linspace(0, 3, n)) * 10, np.zeros(n)], axis=1)
    yaw = np.linspace(-3.0, 3.0, n)
    q_true = np.stack([np.zeros(n), np.zeros(n), np.sin(yaw / 2), np.cos(yaw / 2)], axis=1)
    t_est = t_true + rng.normal(0, noise, (n, 3))
    q_est = q_true + rng.normal(0, 0.01, (n, 4))
    q_est /= np.linalg.norm(q_est, axis=1, keepdims=True)
    q_est[::3] *= -1.0
    return Track(name, stamps, t_true, q_true, t_est, q_est, np.arange(n))


def test_tum_round_trip_is_exact(tmp_path: Path) -> None:
    tr = _track("fused")
    write_tum(tmp_path / "a.tum", tr.timestamps_ns, tr.t_est, tr.q_est)
    stamps, pos, quat = read_tum(tmp_path / "a.tum")
    assert stamps.tolist() == tr.timestamps_ns.tolist()
    assert np.array_equal(pos, tr.t_est) and np.array_equal(quat, tr.q_est)
    assert format_tum_time(1_547_131_046_000_000_007) == "1547131046.000000007"
    assert parse_tum_time("1547131046.5") == 1_547_131_046_500_000_000
    (tmp_path / "bad.tum").write_text("# header\n1.0 1 2 3 0 0 0 1\n2.0 1 2 3 0 0 0\n")
    with pytest.raises(UnlocError, match=r"bad\.tum:3: expected 8 values"):
        read_tum(tmp_path / "bad.tum")


def test_report_files_and_figures(tmp_path: Path) -> None:
    tracks = {"fused": _track("fused", seed=1), "L1": _track("L1", noise=1.0, seed=2)}
    out = tmp_path / "rep"
    write_report(out, tracks, sequence="drive", meta={"model": "m.pt"})
    doc = json.loads((out / "report.json").read_text())
    for name, tr in tracks.items():
        expected = error_stats(pose_errors(tr.t_true, tr.q_true, tr.t_est, tr.q_est)).to_dict()
        got = doc["combinations"][name]
        assert got["count"] == expected["count"] == 30
        for key in ("translation_m", "rotation_deg", "rmse_axis", "mae_axis"):
            assert got[key] == pytest.approx(expected[key]), key
        assert got["rmse_per_axis_mean_deg"] == pytest.approx(expected["rmse_rotation_deg"])
        assert (out / f"trajectory_{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        stamps, pos, _ = read_tum(out / f"estimate_{name}.tum")
        assert np.array_equal(pos, tr.t_est) and len(stamps) == 30
    for f in ("error_time.png", "error_cdf.png", "truth.tum", "report.md"):
        assert (out / f).stat().st_size > 100, f
    md = (out / "report.md").read_text()
    fused = doc["combinations"]["fused"]
    assert f"| drive | {fused['translation_m']['mean']:.2f}, {fused['rotation_deg']['mean']:.2f}°" in md
    assert "| Yaw | Roll | Pitch | Rot | X | Y | Z | Trans |" in md
    # a second write replaces the report; nothing else is left in the parent
    write_report(out, {"fused": tracks["fused"]}, sequence="drive")
    assert "L1" not in json.loads((out / "report.json").read_text())["combinations"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.tum", "rep"] or sorted(
        p.name for p in tmp_path.iterdir()
    ) == ["rep"]


def test_report_refuses_foreign_directory(tmp_path: Path) -> None:
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(UnlocError, match="not an unloc report directory"):
        write_report(tmp_path, {"fused": _track("fused")}, sequence="s", plots=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]


def _utm_track(name: str, noise: float, seed: int, n: int = 40) -> Track:
    """A drive heading north-east in Oxford's UTM world (x northing, y easting): large coordinates."""
    tr = _track(name, n=n, noise=noise, seed=seed)
    base = np.array([5_735_812.4, 620_077.6, 0.0])
    shift = lambda t: base + t[:, [1, 0, 2]]  # noqa: E731  north 10 m wiggle, east 50 m
    return Track(name, tr.timestamps_ns, shift(tr.t_true), tr.q_true, shift(tr.t_est), tr.q_est,
                 tr.sample_index)


def test_report_md_names_only_files_it_wrote_with_the_ablation_names(tmp_path: Path) -> None:
    """With --ablation the fused combination is `all`: report.md's evo line names estimate_all.tum, and
    every file report.md names is in the folder."""
    import re

    tracks = {"L1": _track("L1", seed=1), "all": _track("all", seed=2)}
    write_report(tmp_path / "rep", tracks, sequence="drive", plots=False)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "`evo_ape tum truth.tum estimate_all.tum`" in md
    named = set(re.findall(r"[\w+\-]+\.(?:tum|png|json|md)", md))
    assert named and named <= {p.name for p in (tmp_path / "rep").iterdir()}, named
    write_report(tmp_path / "rep2", {"fused": _track("fused"), "L1": _track("L1")}, sequence="d", plots=False)
    assert "`evo_ape tum truth.tum estimate_fused.tum`" in (tmp_path / "rep2" / "report.md").read_text()


def test_report_json_keeps_the_distance_rmse_apart_from_the_mean_of_axis_rmses(tmp_path: Path) -> None:
    tr = _track("fused", noise=2.0, seed=4)
    write_report(tmp_path / "rep", {"fused": tr}, sequence="drive", plots=False)
    got = json.loads((tmp_path / "rep" / "report.json").read_text())["combinations"]["fused"]
    d = tr.t_est - tr.t_true
    assert got["translation_m"]["rmse"] == pytest.approx(np.sqrt(np.mean(np.sum(d * d, axis=1))))
    assert got["rmse_per_axis_mean_m"] == pytest.approx(np.mean(np.sqrt(np.mean(d * d, axis=0))))
    assert got["mae_per_axis_mean_m"] == pytest.approx(np.mean(np.abs(d)))
    assert got["translation_m"]["rmse"] > 1.5 * got["rmse_per_axis_mean_m"]  # two different figures
    for old in ("rmse_translation_m", "rmse_rotation_deg", "mae_translation_m", "mae_rotation_deg"):
        assert old not in got
    md = (tmp_path / "rep" / "report.md").read_text()
    assert f"| {got['translation_m']['rmse']:.3f} |" in md  # the RMSE t column
    assert "mean of the three axes' RMSE" in md


def test_trajectory_plots_are_maps_east_right_north_up_in_plain_metres() -> None:
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    tracks = {"fused": _utm_track("fused", 0.5, 1), "L1": _utm_track("L1", 3.0, 2)}
    errors = {n: tr.errors() for n, tr in tracks.items()}
    figs = figures(tracks, errors, OXFORD_WORLD)
    try:
        top = max(float(e.translation_m.max()) for e in errors.values())
        for name, tr in tracks.items():
            fig = figs[f"trajectory_{name}.png"]
            ax = fig.axes[0]
            fig.canvas.draw()
            assert ax.get_xlabel() == "easting − 620078 (m)" and ax.get_ylabel() == "northing − 5735812 (m)"
            assert ax.xaxis.get_offset_text().get_text() == "" == ax.yaxis.get_offset_text().get_text()
            ticks = [t.get_text() for t in ax.get_yticklabels() + ax.get_xticklabels()]
            assert all(len(t.replace("−", "-").lstrip("-").split(".")[0]) <= 3 for t in ticks), ticks
            truth = next(line for line in ax.get_lines() if line.get_label() == "truth")
            assert np.allclose(truth.get_xdata(), tr.t_true[:, 1] - 620078)  # easting to the right
            assert np.allclose(truth.get_ydata(), tr.t_true[:, 0] - 5735812)  # northing up
            (links,) = [c for c in ax.collections if isinstance(c, LineCollection)]
            segs = links.get_segments()
            assert len(segs) == len(tr.timestamps_ns)
            assert np.allclose(segs[5][1], [tr.t_est[5, 1] - 620078, tr.t_est[5, 0] - 5735812])
            marks = {line.get_label(): (line.get_xdata()[0], line.get_ydata()[0]) for line in ax.get_lines()}
            assert np.allclose(marks["start"], (tr.t_true[0, 1] - 620078, tr.t_true[0, 0] - 5735812))
            assert np.allclose(marks["end"], (tr.t_true[-1, 1] - 620078, tr.t_true[-1, 0] - 5735812))
            (dots,) = [c for c in ax.collections if not isinstance(c, LineCollection)]
            assert dots.get_clim() == pytest.approx((0.0, top))  # one scale for every combination
    finally:
        plt.close("all")


def test_trajectory_plots_of_a_rep103_map_and_of_an_older_world() -> None:
    """A file in REP-103 frames (`map: ENU`, x east, y north, origin at the UTM grid corner) draws map x
    to the right and y up, labelled in easting/northing with the grid corner added back; a file of the
    older converter (Oxford's `world`, x northing, y easting, z down) keeps y to the right and x up."""
    import matplotlib.pyplot as plt

    old = _utm_track("fused", 0.5, 1, n=8)
    corner = np.array([600_000.0, 5_700_000.0, 0.0])
    to_map = lambda t: t[:, [1, 0, 2]] * [1.0, 1.0, -1.0] - corner  # noqa: E731  NED to ENU, less the corner
    new = Track("fused", old.timestamps_ns, to_map(old.t_true), old.q_true, to_map(old.t_est), old.q_est,
                old.sample_index)
    cases = (("map: ENU: x east, y north, z up", new, (600_000.0, 5_700_000.0), 0),
             (OXFORD_WORLD, old, (0.0, 0.0), 1))
    try:
        for world, tr, map_origin, right in cases:
            fig = figures({"fused": tr}, {"fused": tr.errors()}, world, map_origin)["trajectory_fused.png"]
            ax = fig.axes[0]
            assert (ax.get_xlabel(), ax.get_ylabel()) == ("easting − 620078 (m)", "northing − 5735812 (m)")
            truth = next(line for line in ax.get_lines() if line.get_label() == "truth")
            first = np.round(tr.t_true[0])
            assert np.allclose(truth.get_xdata(), tr.t_true[:, right] - first[right])
            assert np.allclose(truth.get_ydata(), tr.t_true[:, 1 - right] - first[1 - right])
            # the same drive, seen the same way from above: east to the right, north up
            assert np.allclose(truth.get_xdata(), old.t_true[:, 1] - 620078)
            assert np.allclose(truth.get_ydata(), old.t_true[:, 0] - 5735812)
            plt.close(fig)
    finally:
        plt.close("all")
    local = map_view("map: the drive's start, x forward, y left, z up (no geographic origin)")
    assert (local.right, local.up, local.right_name) == (0, 1, "map x (forward at the start)")
    enu = map_view("map: gt_poses.txt's world, x east, y north, z up (no geographic origin)", None, (1e5, 0))
    assert (enu.right, enu.up) == (0, 1) and enu.labels() == ("map x east − 0 (m)", "map y north − 0 (m)")


def test_map_view_follows_the_world_frame() -> None:
    assert (map_view(OXFORD_WORLD).right, map_view(OXFORD_WORLD).up) == (1, 0)
    forward = map_view("the vehicle frame at the first VO pose (x forward, y right, z down)")
    assert (forward.right, forward.up) == (1, 0)
    for zup in ("", None, "UTM zone 10 (x east, y north, z up)"):
        assert (map_view(zup).right, map_view(zup).up, map_view(zup).right_name) == (0, 1, "world x")
    view = map_view("", np.array([[10.6, -3.2, 1.0], [11.0, -3.0, 1.0]]))
    assert view.origin == (11.0, -3.0) and view.labels() == ("world x − 11 (m)", "world y − -3 (m)")


def test_error_plots_keep_the_legend_off_the_lines_and_the_fused_line_on_top() -> None:
    import matplotlib.pyplot as plt

    tracks = {n: _track(n, noise=0.5 + i, seed=i) for i, n in enumerate(("L1", "L2", "C1", "R", "all"))}
    figs = figures(tracks, {n: tr.errors() for n, tr in tracks.items()})
    try:
        for fname in ("error_time.png", "error_cdf.png"):
            fig = figs[fname]
            fig.canvas.draw()
            renderer = fig.canvas.get_renderer()
            legend = next(ax.get_legend() for ax in fig.axes if ax.get_legend() is not None)
            box = legend.get_window_extent(renderer)
            for ax in fig.axes:
                assert not box.overlaps(ax.get_window_extent(renderer)), fname
            assert legend.get_texts()[0].get_text() == "all"  # the fused combination first
            for ax in fig.axes:
                lines = {line.get_label(): line for line in ax.get_lines()}
                fused = lines.pop("all")
                assert fused.get_linewidth() > 2 * max(line.get_linewidth() for line in lines.values())
                assert fused.get_zorder() > max(line.get_zorder() for line in lines.values())
    finally:
        plt.close("all")
