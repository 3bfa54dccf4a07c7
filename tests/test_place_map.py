"""The retrieval refinement: descriptors of the network's own features, the map, its storage, and
`unloc train` / `unloc score --refine retrieval --baseline` on a drive whose places are known."""

from __future__ import annotations

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from tools.fixtures.sample_mcap import (
    TINY_CONFIG,
    camera_rgb,
    landmarks,
    lidar_points,
    trajectory,
    write_drive,
)
from unloc_core.checkpoint import load_checkpoint, save_checkpoint
from unloc_core.config import preset
from unloc_core.frames import ImageFrame, LidarFrame
from unloc_core.localizer import Localizer, refine_mode
from unloc_core.model import UnLoc
from unloc_core.normalize import PoseNormalizer
from unloc_core.place_map import MapSettings, PlaceMap, build_place_map, raw_descriptor
from unloc_core.preprocess import Preprocessor
from unloc_stream.cli.main import main
from unloc_stream.rig import default_sensors

CFG = preset("small", **TINY_CONFIG)
L1 = "velodyne_left"
N = 16


def _frames() -> tuple[np.ndarray, np.ndarray, list[LidarFrame], list[ImageFrame]]:
    _, pos, yaw = trajectory(N, 0, 1)
    marks = landmarks()
    lidar, cams = [], []
    for i in range(N):
        pts = lidar_points(pos[i], float(yaw[i]), marks)
        lidar.append(LidarFrame(np.column_stack([pts[n] for n in ("x", "y", "z", "intensity")]), i))
        cams.append(ImageFrame(camera_rgb(pos[i], float(yaw[i])), i, "rgb8"))
    quats = np.stack([[0.0, 0.0, math.sin(a / 2), math.cos(a / 2)] for a in yaw])
    return pos, quats, lidar, cams


def _map(model: UnLoc, pre: Preprocessor, rows: list[int]) -> PlaceMap:
    pos, quats, lidar, cams = _frames()
    parts = {
        "velodyne_left": [(pre.collate(L1, [pre.prepare(L1, lidar[i]) for i in rows]),
                           pos[rows], quats[rows])],
        "mono_left": [(pre.collate("mono_left", [pre.prepare("C1", cams[i]) for i in rows]),
                       pos[rows], quats[rows])],
    }
    # Every ring of the grid: the mechanism under test, on an untrained network's features (the default
    # pooling is chosen on trained ones, by tools/bench/accuracy.py).
    return build_place_map(model, parts, MapSettings(k=1, rings=model.lidar.voxelize.grid_size[0]))


def test_a_mapped_frame_is_found_at_its_own_pose_and_a_new_one_between_its_neighbours() -> None:
    torch.manual_seed(0)
    model, pre = UnLoc(CFG).eval(), Preprocessor(CFG)
    pos, quats, lidar, _ = _frames()
    every = list(range(N))
    pm = _map(model, pre, every)
    with torch.no_grad():
        raw = raw_descriptor(model, pre.collate(L1, [pre.prepare(L1, f) for f in lidar]), pm.settings)
        p, q, score = pm.locate("velodyne_left", raw)
    np.testing.assert_allclose(p, pos, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(q * quats, axis=1)), 1.0, atol=1e-9)
    np.testing.assert_allclose(score, 1.0, atol=1e-4)
    # Odd frames left out of the map: each is placed at a neighbouring even frame, not across the drive.
    pm = _map(model, pre, every[::2])
    with torch.no_grad():
        raw = raw_descriptor(model, pre.collate(L1, [pre.prepare(L1, lidar[i]) for i in every[1::2]]),
                             pm.settings)
        p, _, _ = pm.locate("velodyne_left", raw)
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1).max()
    assert np.linalg.norm(p - pos[1::2], axis=1).max() <= step + 1e-6
    with pytest.raises(ValueError, match="radar: the place map has no frames of this sensor"):
        pm.locate("radar", raw)


def test_a_frame_taken_the_other_way_round_is_found_turned() -> None:
    from dataclasses import replace

    from unloc_core.geometry import rotation_error_deg

    torch.manual_seed(0)
    model, pre = UnLoc(CFG).eval(), Preprocessor(CFG)
    pos, quats, lidar, _ = _frames()
    pm = _map(model, pre, list(range(N)))
    turned = [LidarFrame(f.points * np.array([-1, -1, 1, 1], np.float32), f.timestamp_ns) for f in lidar]
    batch = pre.collate(L1, [pre.prepare(L1, f) for f in turned])
    p, _, _ = pm.locate_batch(model, batch)
    assert np.linalg.norm(p - pos, axis=1).mean() > 1.0  # compared as it is, it matches badly
    pm.settings = replace(pm.settings, turned=True)
    p, q, _ = pm.locate_batch(model, batch)
    np.testing.assert_allclose(p, pos, atol=1e-6)
    np.testing.assert_allclose(rotation_error_deg(q, quats), 180.0, atol=1e-4)  # the heading turned
    p, q, _ = pm.locate_batch(model, pre.collate(L1, [pre.prepare(L1, f) for f in lidar]))
    np.testing.assert_allclose(p, pos, atol=1e-6)  # untouched frames still match as they are
    np.testing.assert_allclose(rotation_error_deg(q, quats), 0.0, atol=1e-4)


def test_the_map_round_trips_through_a_weights_only_checkpoint(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model, pre = UnLoc(CFG).eval(), Preprocessor(CFG)
    pm = _map(model, pre, list(range(N)))
    path = tmp_path / "m.pt"
    chosen = default_sensors().subset(("velodyne_left", "mono_left"))
    save_checkpoint(path, model, PoseNormalizer.fit(_frames()[0]), chosen, {}, pm)
    ck = load_checkpoint(path)
    assert ck.place_map is not None and set(ck.place_map.sensors) == {"velodyne_left", "mono_left"}
    for s, places in pm.sensors.items():
        back = ck.place_map.sensors[s]
        np.testing.assert_allclose(back.positions, places.positions)
        assert torch.allclose(back.descriptors, places.descriptors, atol=2e-3)  # stored as float16
    assert refine_mode("auto", ck.place_map) == "retrieval" and refine_mode("auto", None) == "none"
    with pytest.raises(ValueError, match="has no place map for --refine retrieval"):
        refine_mode("retrieval", None)
    state = pm.to_state()
    state["sensors"]["mono_left"]["positions"] = torch.zeros(3, 3)
    with pytest.raises(ValueError, match=r"m\.pt: place map of mono_left: inconsistent shapes"):
        PlaceMap.from_state(state, "m.pt")
    loc = Localizer(ck.build_model(), ck.normalizer, ck.sensor_set, ck.model_id, "cpu",
                    place_map=ck.place_map, refine="retrieval")
    pos, _, lidar, cams = _frames()
    pred = loc.predict({"L1": lidar[5], "C1": cams[5]})
    np.testing.assert_allclose(pred.per_sensor["velodyne_left"].position, pos[5], atol=1e-6)
    np.testing.assert_allclose(pred.fused.position, pos[5], atol=1e-6)


def test_a_version_1_map_reads_with_the_grid_maxed_over_rings_only_as_it_was_built() -> None:
    torch.manual_seed(0)
    model, pre = UnLoc(CFG).eval(), Preprocessor(CFG)
    pm = _map(model, pre, list(range(N)))
    state = pm.to_state()
    assert state["version"] == 2 and state["settings"]["avg_rings"] == 12
    state["version"] = 1
    del state["settings"]["avg_rings"]
    old = PlaceMap.from_state(state, "old.pt")
    assert old.settings.avg_rings == 0 and old.settings.rings == pm.settings.rings
    batch = pre.collate(L1, [pre.prepare(L1, f) for f in _frames()[2][:3]])
    with torch.no_grad():
        both = raw_descriptor(model, batch, MapSettings(rings=12, avg_rings=6))
        maxed = raw_descriptor(model, batch, MapSettings(rings=12, avg_rings=0))
        averaged = raw_descriptor(model, batch, MapSettings(rings=0, avg_rings=6))
    # side by side, each view centred and of unit length: both count alike in the cosine
    half = maxed.shape[1]
    assert both.shape[1] == half + averaged.shape[1]
    np.testing.assert_allclose(both[:, :half].norm(dim=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(both[:, half:].norm(dim=1), 1.0, atol=1e-5)
    torch.testing.assert_close(both[:, :half], maxed / maxed.norm(dim=1, keepdim=True))
    torch.testing.assert_close(both[:, half:], averaged / averaged.norm(dim=1, keepdim=True))
    state["version"] = 3
    with pytest.raises(ValueError, match=r"old\.pt: place map version 3, this unloc reads 1 to 2"):
        PlaceMap.from_state(state, "old.pt")
    with pytest.raises(ValueError, match="bad place-map settings"):
        MapSettings(avg_rings=-1)
    with pytest.raises(ValueError, match="bad place-map settings"):
        MapSettings(rings=0, avg_rings=0)


def test_train_stores_a_map_and_score_retrieves_beside_the_baseline(tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture) -> None:
    sensors = ("velodyne_left", "mono_left", "radar")
    train = write_drive(tmp_path / "train.mcap", n_samples=20, sensors=sensors)
    test = write_drive(tmp_path / "test.mcap", n_samples=20, sensors=sensors,
                       start_ns=1_600_000_000_000_000_000)
    config = tmp_path / "cfg.json"
    config.write_text(json.dumps(TINY_CONFIG))
    model = tmp_path / "m.pt"
    assert main(["train", str(train), "-o", str(model), "--config", str(config), "--epochs", "1",
                 "--batch-size", "4", "--no-cache", "--workers", "0", "-q", "--holdout-every", "5"]) == 0
    out = capsys.readouterr().out
    assert "place map: " in out
    ck = load_checkpoint(model)
    assert ck.place_map is not None
    # every frame of every sensor with its own pose: 20 per sensor, every 5th held out for validation
    assert sum(len(p.positions) for p in ck.place_map.sensors.values()) == 48
    assert set(ck.meta["place_map_validation"]) == set(sensors)
    for refine in ("retrieval", "none"):
        report = tmp_path / f"report_{refine}"
        assert main(["score", str(test), "--model", str(model), "--report", str(report), "--refine", refine,
                     "--baseline", str(train), "--workers", "0", "-q", "--no-plots"]) == 0
    retr = json.loads((tmp_path / "report_retrieval" / "report.json").read_text())
    reg = json.loads((tmp_path / "report_none" / "report.json").read_text())
    assert retr["meta"]["refine"] == "retrieval" and reg["meta"]["refine"] == "none"
    # the test drive repeats the train drive's places: retrieval lands on them, one epoch of regression
    # does not; the baseline finds the same places too
    step = float(np.linalg.norm(np.diff(trajectory(20, 0, 1)[1], axis=0), axis=1).max())
    fused = retr["combinations"]["fused"]["translation_m"]["mean"]
    assert fused < step
    assert reg["combinations"]["fused"]["translation_m"]["mean"] > 2 * fused
    base = retr["baseline"]["fused"]
    assert base["translation_m"]["mean"] < step
    assert base["ratio_translation"] == pytest.approx(fused / max(base["translation_m"]["mean"], 0.5))
    md = (tmp_path / "report_retrieval" / "report.md").read_text()
    assert "Against the place-recognition baseline" in md


def test_the_prepared_input_cache_cannot_run_code(tmp_path: Path) -> None:
    from unloc_core.preprocess import preprocess_id
    from unloc_stream.batch.samples import PrepareFactory, cache_key, load_prepared

    drive = write_drive(tmp_path / "d.mcap", n_samples=4, sensors=("velodyne_left",))
    cache = tmp_path / "cache"
    args = (drive, ["velodyne_left"], PrepareFactory(CFG.to_dict()), preprocess_id(CFG), cache, 0)
    _, first, hit = load_prepared(*args)
    assert not hit
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self) -> tuple:
            return (marker.write_text, ("pwned",))

    (cache_file,) = cache.glob("*.pt")
    assert cache_file.name.endswith(f"{cache_key(drive, preprocess_id(CFG))}.pt")
    cache_file.write_bytes(pickle.dumps({"version": 2, "inputs": Payload(), "sensors": ["velodyne_left"]}))
    _, again, hit = load_prepared(*args)
    assert not marker.exists() and not hit  # refused, rebuilt from the file
    feats = [x[0]["velodyne_left"].tensors["features"] for x in (first, again)]
    assert torch.equal(*feats)
    _, third, hit = load_prepared(*args)
    assert hit and third[0]["velodyne_left"].timestamp_ns == first[0]["velodyne_left"].timestamp_ns


def test_the_descriptor_benchmark_places_a_mapped_drive_on_itself_with_every_variant(tmp_path: Path) -> None:
    from tools.bench import place_descriptors

    drive = write_drive(tmp_path / "d.mcap", n_samples=12, sensors=(L1, "radar"))
    sensors = default_sensors().subset((L1, "radar"))
    torch.manual_seed(0)
    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, UnLoc(CFG, sensors), PoseNormalizer.fit(_frames()[0]), sensors)
    out = tmp_path / "figures.json"
    assert place_descriptors.main(["--model", str(ckpt), "--map", str(drive), "--queries", str(drive),
                                   "--workers", "0", "-q", "--json", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert list(results) == [L1] and list(results[L1]) == list(place_descriptors.VARIANTS)
    for figures in results[L1].values():
        # every sample's LiDAR frame is in the map: found at (or beside) its own pose
        assert figures["count"] == 12 and figures["far"] == 0 and figures["max_m"] < 0.5
