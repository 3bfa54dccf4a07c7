"""The scorer's estimate sink in process and in its own process: same file and tracks; errors, aborts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tools.fixtures.sample_mcap import write_drive
from unloc_stream.batch.estimate_sink import Combination, EstimateSink, SinkProcess
from unloc_stream.batch.samples import read_samples
from unloc_stream.errors import UnlocError
from unloc_stream.mcap.reader import McapReader

RIGHT_1M = np.array([1.0, 0.0, 0.0])
COMBOS = [Combination("fused", ("velodyne_left", "mono_left")), Combination("L1", ("velodyne_left",))]
META = {"source": "d.mcap", "model": "m.pt", "model_id": "abc", "combinations": "fused,L1"}


def _rows(groups) -> list:
    rows = []
    for g in groups:
        left = (g.position + RIGHT_1M, np.array([0.0, 0.0, 0.0, 1.0]), g.timestamp_ns - 5)
        cam = (g.position + 3 * RIGHT_1M, np.array([0.0, 0.0, np.sin(0.05), np.cos(0.05)]), g.timestamp_ns)
        rows.append((g.index, {"velodyne_left": left, "mono_left": cam}, 2.5))
    return rows


def _messages(path: Path) -> list[tuple[str, int, bytes]]:
    with McapReader(path) as r:
        return [(m.topic, m.log_time_ns, bytes(m.data)) for m in r.messages()]


def test_sink_process_writes_what_the_in_process_sink_writes(tmp_path: Path) -> None:
    drive = write_drive(tmp_path / "d.mcap", n_samples=6, sensors=("velodyne_left", "mono_left"))
    groups = read_samples(drive)
    rows = _rows(groups)
    here = EstimateSink(tmp_path / "a.mcap", COMBOS, groups, META, "abc")
    here.add_batch(rows[:3])
    here.add_batch(rows[3:])
    tracks_here = here.close()
    there = SinkProcess(tmp_path / "b.mcap", COMBOS, groups, META, "abc")
    there.add_batch(rows[:3])
    there.add_batch(rows[3:])
    tracks_there = there.close()
    assert _messages(tmp_path / "a.mcap") == _messages(tmp_path / "b.mcap")
    assert set(tracks_here) == set(tracks_there) == {"fused", "L1"}
    for name in tracks_here:
        a, b = tracks_here[name], tracks_there[name]
        assert np.array_equal(a.t_est, b.t_est) and np.array_equal(a.q_est, b.q_est)
        assert np.array_equal(a.timestamps_ns, b.timestamps_ns)
    fused = tracks_here["fused"]
    truth = np.stack([g.position for g in groups])
    assert np.allclose(fused.t_est, truth + 2 * RIGHT_1M)  # the mean of +1 m and +3 m
    assert np.allclose(tracks_here["L1"].t_est, truth + RIGHT_1M)


def test_sink_process_error_is_raised_here_and_abort_leaves_nothing(tmp_path: Path) -> None:
    groups = read_samples(write_drive(tmp_path / "d.mcap", n_samples=4, sensors=("velodyne_left",)))
    sink = SinkProcess(tmp_path / "o.mcap", COMBOS, groups, META, "abc")
    sink.add_batch([(99, {"velodyne_left": (np.zeros(3), np.array([0, 0, 0, 1.0]), 1)}, 1.0)])
    with pytest.raises(UnlocError, match=r"estimate writer: KeyError: 99"):
        sink.close()
    sink.abort()
    assert not (tmp_path / "o.mcap").exists() and not (tmp_path / "o.mcap.partial").exists()

    sink = SinkProcess(tmp_path / "p.mcap", COMBOS, groups, META, "abc")
    sink.add_batch(_rows(groups)[:2])
    sink.abort()
    assert not (tmp_path / "p.mcap").exists() and not (tmp_path / "p.mcap.partial").exists()
