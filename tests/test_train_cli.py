"""`unloc train` on a small MCAP drive: validation per sensor, cache, resume, seeds, fine-tune, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from tools.fixtures.sample_mcap import TINY_CONFIG, write_drive
from unloc_core.checkpoint import load_checkpoint
from unloc_stream.batch import samples as samples_mod
from unloc_stream.cli.main import main
from unloc_stream.mcap import foxglove_msgs as fm
from unloc_stream.mcap.writer import McapWriter
from unloc_stream.rig import default_sensors


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("train")
    path = write_drive(d / "drive.mcap", n_samples=16, sensors=("velodyne_left", "mono_left"))
    cfg = d / "tiny.json"
    cfg.write_text(json.dumps(TINY_CONFIG))
    return path, cfg


def _args(drive: tuple[Path, Path], out: Path, cache: Path, *extra: str, new_model: bool = True) -> list[str]:
    path, cfg = drive
    size = ["--config", str(cfg)] if new_model else []
    return [
        "train",
        str(path),
        "-o",
        str(out),
        *size,
        "--batch-size",
        "4",
        "--lr",
        "1e-3",
        "--threads",
        "1",
        "--workers",
        "0",
        "--cache-dir",
        str(cache),
        "--holdout-every",
        "4",
        "--frames",  # these tests count the common-ground-truth samples; tests/test_place_map.py the frames
        "samples",
        "-q",
        *extra,
    ]


def test_train_resume_cache_and_seed(drive, tmp_path: Path, capsys, monkeypatch) -> None:
    ckpt, cache = tmp_path / "m.pt", tmp_path / "cache"
    assert main(_args(drive, ckpt, cache, "--epochs", "1")) == 0
    out = capsys.readouterr().out
    assert "training small-custom on 12 samples (4 validation)" in out
    assert "epoch 1/1" in out and "val L1 " in out and " C1 " in out
    first = load_checkpoint(ckpt)
    assert first.sensors == ("velodyne_left", "mono_left")
    assert first.meta["epochs"] == 1
    val = first.meta["history"][0]["validation"]
    assert set(val) == {"velodyne_left", "mono_left"} and val["velodyne_left"]["count"] == 4
    assert len(list(cache.glob("drive-*.pt"))) == 1

    # Resume: the frames come from the cache, the MCAP sensor data is never decoded again.
    def no_decoding(*args: object, **kwargs: object) -> None:
        raise AssertionError("decoded MCAP although the prepared inputs are cached")

    monkeypatch.setattr(samples_mod, "iter_sample_inputs", no_decoding)
    assert main(_args(drive, ckpt, cache, "--epochs", "2", "--resume", new_model=False)) == 0
    out = capsys.readouterr().out
    assert "from the prepared-input cache" in out and "epoch 2/2" in out and "epoch 1/2" not in out
    resumed = load_checkpoint(ckpt)
    assert resumed.meta["epochs"] == 2 and len(resumed.meta["history"]) == 2
    assert resumed.model_id != first.model_id
    assert main(_args(drive, ckpt, cache, "--epochs", "2", "--resume", new_model=False)) == 0
    assert "already trained for 2 epochs" in capsys.readouterr().out

    # The same seed gives the same weights.
    again = tmp_path / "again.pt"
    assert main(_args(drive, again, cache, "--epochs", "1")) == 0
    assert load_checkpoint(again).model_id == first.model_id
    # Another network on the same preprocessing (here: wider point MLP) reuses the cached inputs
    # (decoding is still forbidden); another preprocessing (image size) is a new cache file.
    wider = tmp_path / "wider.json"
    wider.write_text(json.dumps({**TINY_CONFIG, "point_mlp": [16, 32, 24]}))
    assert main(_args((drive[0], wider), tmp_path / "wider.pt", cache, "--epochs", "1")) == 0
    assert load_checkpoint(tmp_path / "wider.pt").config.point_mlp == (16, 32, 24)
    assert len(list(cache.glob("drive-*.pt"))) == 1
    monkeypatch.undo()
    bigger = tmp_path / "bigger.json"
    bigger.write_text(json.dumps({**TINY_CONFIG, "image_size": 48}))
    assert main(_args((drive[0], bigger), tmp_path / "bigger.pt", cache, "--epochs", "1")) == 0
    assert len(list(cache.glob("drive-*.pt"))) == 2
    # Point jitter moves the LiDAR inputs, so the weights differ; the setting is kept for a resume.
    jittered = tmp_path / "jittered.pt"
    assert main(_args(drive, jittered, cache, "--epochs", "1", "--point-jitter", "0.05")) == 0
    assert load_checkpoint(jittered).model_id != first.model_id
    state = torch.load(jittered.with_name("jittered.pt.train-state.pt"), weights_only=True)
    assert state["settings"]["point_jitter_m"] == 0.05

    # Fine-tune the checkpoint on LiDAR alone.
    tuned = tmp_path / "tuned.pt"
    assert (
        main(
            _args(
                drive, tuned, cache, "--epochs", "1", "--sensors", "L1", "--init", str(ckpt), new_model=False
            )
        )
        == 0
    )
    ft = load_checkpoint(tuned)
    assert ft.sensors == ("velodyne_left",) and ft.config == resumed.config
    assert ft.meta["init"] == str(ckpt)


def test_bad_input_one_line_and_no_output(drive, tmp_path: Path, capsys) -> None:
    bare = tmp_path / "bare.mcap"
    with McapWriter(bare) as w:
        w.write("/gps/ins", fm.POSE_IN_FRAME, fm.pose_in_frame(1, "world", [0, 0, 0], [0, 0, 0, 1]), 1)
    out = tmp_path / "m.pt"
    path, cfg = drive
    rc = main(["train", str(bare), "-o", str(out), "--config", str(cfg), "-q", "--no-cache"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "bare.mcap" in err and "/unloc/samples" in err
    rc = main(
        ["train", str(path), "-o", str(out), "--config", str(cfg), "-q", "--no-cache", "--sensors", "L1,R"]
    )
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "radar" in err and "drive.mcap" in err
    bad_cfg = tmp_path / "bad.json"
    bad_cfg.write_text('{"image_sise": 32}')
    rc = main(["train", str(path), "-o", str(out), "--config", str(bad_cfg), "-q", "--no-cache"])
    assert rc == 2 and "image_sise" in capsys.readouterr().err
    rc = main(["train", str(path), "-o", str(out), "--config", str(cfg), "-q", "--loss-init", "0"])
    assert rc == 2 and "--loss-init must be two numbers S_T,S_R, got '0'" in capsys.readouterr().err
    rc = main(["train", str(path), "-o", str(out), "--config", str(cfg), "-q", "--loss-weight-lr", "-1"])
    assert rc == 2 and "--loss-weight-lr must be positive" in capsys.readouterr().err
    rc = main(["train", str(path), "-o", str(out), "--config", str(cfg), "-q", "--point-jitter", "-0.1"])
    assert rc == 2 and "--point-jitter must be a distance >= 0 m, got -0.1" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.json", "bare.mcap"]
    assert torch.get_num_threads() >= 1


def test_outputs_devices_and_inputs_are_checked_before_any_work(drive, tmp_path: Path, capsys) -> None:
    path, _cfg = drive
    cache = tmp_path / "cache"

    def refused(argv: list[str], message: str) -> None:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert len(err.splitlines()) == 1 and message in err, err

    refused(_args(drive, tmp_path / "nodir" / "m.pt", cache), "nodir/m.pt: cannot write: directory")
    kept = tmp_path / "kept.pt"
    kept.write_bytes(b"an earlier checkpoint")
    refused(_args(drive, kept, cache), "kept.pt: exists (use --force to replace it, or --resume")
    assert kept.read_bytes() == b"an earlier checkpoint"
    new = tmp_path / "m.pt"
    refused([*_args(drive, new, cache), "--val", str(path)], "drive.mcap: given twice")
    refused([*_args(drive, new, cache), "--device", "cuda:99"], "--device cuda:99: ")
    refused([*_args(drive, new, cache), "--device", "tpu0"], "--device tpu0: not a torch device")
    refused(["score", str(path), "--model", str(kept), "-o", str(kept), "--device", "cpu"], "kept.pt: exists")
    refused(["score", str(path), "--model", str(kept), "-o", str(tmp_path / "s.mcap"), "--device", "foo"],
            "--device foo: not a torch device")
    refused(["score", str(path), "--model", str(kept), "-o", str(tmp_path / "s.mcap"), "--report", "/proc/r"],
            "/proc/r: cannot write in /proc")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:100])
    refused(_args((cut, drive[1]), new, cache), "cut.mcap: no /unloc/samples topic in what can be read: the "
            "file is damaged")
    assert not new.exists() and not (tmp_path / "s.mcap").exists() and not cache.exists()


def test_a_reader_that_goes_away_ends_the_output_quietly() -> None:
    import subprocess
    import sys

    code = ("import os, sys\nr, w = os.pipe()\nos.close(r)\nos.dup2(w, 1)\n"
            "from unloc_stream.cli.main import main\nsys.exit(main(['model', '--preset', 'small']))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 141 and res.stderr == ""


def test_resume_continues_the_run_with_its_own_options(drive, tmp_path: Path, capsys) -> None:
    """Options left out take the run's values (the same weights as repeating them); another value, other
    files, or a checkpoint whose train state is from another epoch are refused."""
    import shutil

    path, _cfg = drive
    cache = tmp_path / "cache"
    full, short = tmp_path / "full.pt", tmp_path / "short.pt"
    assert main(_args(drive, full, cache, "--epochs", "1", "--weight-decay", "0")) == 0
    for suffix in ("", ".train-state.pt"):
        shutil.copy(f"{full}{suffix}", f"{short}{suffix}")
    assert main(_args(drive, full, cache, "--epochs", "2", "--weight-decay", "0", "--resume",
                      new_model=False)) == 0
    bare = ["train", str(path), "-o", str(short), "--epochs", "2", "--resume", "--threads", "1", "--workers",
            "0", "--cache-dir", str(cache), "-q"]
    assert main(bare) == 0
    capsys.readouterr()
    assert load_checkpoint(short).model_id == load_checkpoint(full).model_id
    assert load_checkpoint(short).meta["run_options"]["lr"] == 1e-3
    assert main([*bare[:4], "--epochs", "3", *bare[6:], "--lr", "5e-3"]) == 2
    err = capsys.readouterr().err
    assert "--resume: " in err and "--lr 0.005 (the run's: 0.001)" in err and len(err.splitlines()) == 1
    other = tmp_path / "other.mcap"
    shutil.copy(path, other)
    assert main([*bare[:1], str(other), *bare[2:4], "--epochs", "3", *bare[6:]]) == 2
    assert "training files other.mcap (the run's: drive.mcap)" in capsys.readouterr().err
    # A train state from another epoch than the checkpoint (a save cut short by SIGKILL).
    shutil.copy(f"{tmp_path / 'full.pt'}.train-state.pt", tmp_path / "keep.state")
    assert main(_args(drive, full, cache, "--epochs", "3", "--weight-decay", "0", "--resume",
                      new_model=False)) == 0
    shutil.copy(tmp_path / "keep.state", f"{full}.train-state.pt")
    assert main([*bare[:3], str(full), "--epochs", "4", *bare[6:]]) == 2
    assert "full.pt: holds epoch 3 but full.pt.train-state.pt epoch 2" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--batch-size", "1"], "--batch-size 1: must be >= 2"),
    (["--holdout-every", "1"], "--holdout-every 1: must be 0 (no holdout) or >= 2"),
    (["--lr", "nan"], "--lr nan: must be a finite number > 0"),
    (["--weight-decay", "-1"], "--weight-decay -1.0: must be a finite number >= 0"),
    (["--threads", "0"], "--threads 0: must be >= 1"),
    (["--sensors", ""], "--sensors: empty"),
    (["--accumulate", "0"], "--accumulate 0: must be >= 1"),
    (["--accumulate", "5"], "--accumulate 5: more passes than --batch-size 4"),
])
def test_bad_training_options_are_refused_before_any_work(drive, tmp_path: Path, capsys, extra: list[str],
                                                          message: str) -> None:
    assert main([*_args(drive, tmp_path / "m.pt", tmp_path / "cache"), *extra]) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and message in err, err
    assert not list(tmp_path.iterdir())


def test_the_output_never_replaces_an_input_and_a_bad_cache_dir_is_one_line(drive, tmp_path: Path,
                                                                            capsys) -> None:
    import shutil

    path, _cfg = drive
    copy = tmp_path / "drive.mcap"
    shutil.copy(path, copy)
    assert main([*_args((copy, drive[1]), copy, tmp_path / "cache"), "--force"]) == 2
    assert "drive.mcap: the output would overwrite an input" in capsys.readouterr().err
    assert copy.read_bytes() == path.read_bytes()
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(_args(drive, tmp_path / "m.pt", blocker)) == 2
    assert f"--cache-dir {blocker}: cannot use it: File exists" in capsys.readouterr().err


def test_resume_refuses_a_train_state_that_would_run_code(drive, tmp_path: Path, capsys) -> None:
    import pickle

    ckpt, cache = tmp_path / "m.pt", tmp_path / "cache"
    assert main(_args(drive, ckpt, cache, "--epochs", "1", "--no-map")) == 0
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self) -> tuple:
            return (marker.write_text, ("pwned",))

    state = ckpt.with_name(ckpt.name + ".train-state.pt")
    state.write_bytes(pickle.dumps({"epoch": Payload()}))
    capsys.readouterr()
    assert main(_args(drive, ckpt, cache, "--epochs", "2", "--resume", new_model=False)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{state}: cannot resume from it" in err
    assert not marker.exists()


def test_a_checkpoint_of_format_1_loads_with_the_preprocessing_it_was_trained_with(tmp_path: Path) -> None:
    import torch

    from unloc_core.checkpoint import load_checkpoint
    from unloc_core.config import preset
    from unloc_core.localizer import Localizer
    from unloc_core.model import UnLoc

    cfg = preset("small")
    old = {k: v for k, v in cfg.to_dict().items()
           if k not in ("lidar_z_up", "point_selection", "point_voxel_m", "point_candidates", "radar_norm")}
    path = tmp_path / "v1.pt"
    torch.save({"format": "unloc-checkpoint", "version": 1, "config": old,
                "state_dict": UnLoc(cfg).state_dict(), "normalizer": {"offset": [0, 0, 0], "scale": 1.0},
                "sensors": ["velodyne_left"], "meta": {}}, path)
    with pytest.raises(ValueError, match="version 1 names its sensors without their modality"):
        load_checkpoint(path)
    ck = load_checkpoint(path, default_sensors())
    legacy = (ck.config.lidar_z_up, ck.config.point_selection, ck.config.radar_norm)
    assert legacy == (False, "index", "fixed")
    assert ck.sensor_set.modality_of("velodyne_left") == "lidar"
    assert ck.place_map is None
    assert Localizer.from_checkpoint(path, "cpu", legacy=default_sensors()).refine == "none"
    torch.save({"format": "unloc-checkpoint", "version": 4, "config": old}, path)
    with pytest.raises(ValueError, match="checkpoint format version 4, this unloc reads 1, 2, 3"):
        load_checkpoint(path)
