"""The package's public API: lazy exports, typed settings that check themselves, the error kinds and their
exit codes, per-dataset convert options, and a conversion through the library that matches the CLI's."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tools.fixtures.mcap_dump import attachments
from tools.fixtures.oxford_sequence import write_oxford_sequence
from unloc_stream.cli.main import EXIT_CODES, build_parser, exit_code, main
from unloc_stream.errors import ConfigError, FormatError, InputError, NetworkError, OutputError, UnlocError
from unloc_stream.rig import default_sensors

ROOT = Path(__file__).resolve().parents[1]


def test_importing_the_package_and_reading_a_file_loads_no_torch(tmp_path: Path) -> None:
    code = ("import sys, unloc_stream as u; names = sorted(u.__all__); "
            "assert u.McapReader.__name__ == 'McapReader' and callable(u.convert); "
            "assert u.ConvertSettings().compression == 'none'; "
            "print(names, 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    names, torch_loaded = out.stdout.rsplit(" ", 1)
    assert torch_loaded.strip() == "False"
    for name in ("convert", "train", "score", "Localizer", "McapReader", "TrainSettings", "ConfigError"):
        assert repr(name) in names


def test_an_unknown_name_is_an_attribute_error() -> None:
    import unloc_stream

    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        unloc_stream.nope  # noqa: B018


def test_train_settings_check_themselves_and_give_the_cli_its_defaults() -> None:
    from unloc_stream.batch.training import DEFAULTS, TrainSettings

    with pytest.raises(ConfigError, match=r"--epochs 0: must be >= 1"):
        TrainSettings(files=("a.mcap",), output="m.pt", epochs=0)
    with pytest.raises(ConfigError, match=r"--loss-init must be two numbers"):
        TrainSettings(files=("a.mcap",), output="m.pt", loss_init="1")
    with pytest.raises(ConfigError, match="give one of them"):
        TrainSettings(files=("a.mcap",), output="m.pt", resume=True, init="other.pt")
    s = TrainSettings(files=["a.mcap"], output="m.pt", val=["v.mcap"], sensors=("L1", "R"))
    assert s.files == (Path("a.mcap"),) and s.val == (Path("v.mcap"),) and s.sensors == "L1,R"
    assert s.record()["files"] == ["a.mcap"] and s.record()["output"] == "m.pt"
    args = build_parser().parse_args(["train", "a.mcap", "-o", "m.pt"])
    for key in ("epochs", "batch_size", "lr", "weight_decay", "loss_init", "schedule", "warmup_epochs",
                "point_jitter", "seed", "holdout_every", "frames", "device"):
        assert getattr(args, key) == DEFAULTS[key], key


def test_the_scale_and_several_file_settings_check_themselves() -> None:
    from unloc_stream.batch.evaluation import ScoreSettings
    from unloc_stream.batch.training import TrainSettings

    base = {"files": ("a.mcap",), "output": "m.pt", "batch_size": 4}
    with pytest.raises(ConfigError, match=r"--accumulate 5: more passes than --batch-size 4"):
        TrainSettings(**base, accumulate=5)
    with pytest.raises(ConfigError, match=r"--precision fp8: use fp32, bf16 or fp16"):
        TrainSettings(**base, precision="fp8")
    with pytest.raises(ConfigError, match=r"--batch-norm global"):
        TrainSettings(**base, batch_norm="global")
    s = TrainSettings(**base, accumulate=2, precision="bf16", batch_norm="frozen")
    assert s.record()["accumulate"] == 2 and s.record()["batch_norm"] == "frozen"
    args = build_parser().parse_args(["score", "a.mcap", "b.mcap", "--model", "m.pt", "--report", "r"])
    assert args.files == [Path("a.mcap"), Path("b.mcap")]
    one = ScoreSettings(files="a.mcap", model="m.pt", report="r")
    assert one.files == (Path("a.mcap"),) and one.file == Path("a.mcap")
    with pytest.raises(ConfigError, match="give one file with it"):
        ScoreSettings(files=("a.mcap", "b.mcap"), report="r", truth="t.mcap")
    with pytest.raises(ConfigError, match=r"give -o OUT \(a folder"):
        ScoreSettings(files=("a.mcap", "b.mcap"), model="m.pt")


def test_a_resume_holds_to_the_run_options_against_the_dataclass_defaults() -> None:
    from unloc_stream.batch.training import TrainSettings, adopt_run_options

    stored = {"lr": 3e-4, "batch_size": 6, "files": ["a.mcap"], "val": []}
    s = adopt_run_options(TrainSettings(files=("a.mcap",), output="m.pt"), stored, Path("m.pt"))
    assert s.lr == 3e-4  # left at its default: the run's value
    with pytest.raises(ConfigError, match=r"--lr 0.001 \(the run's: 0.0003\)"):
        adopt_run_options(TrainSettings(files=("a.mcap",), output="m.pt", lr=1e-3), stored, Path("m.pt"))


KINDS = [ConfigError, InputError, FormatError, OutputError, NetworkError, UnlocError]


@pytest.mark.parametrize("kind", KINDS)
def test_every_error_kind_has_its_exit_code(kind: type[UnlocError]) -> None:
    assert issubclass(kind, UnlocError) and kind in EXIT_CODES
    assert exit_code(kind("x")) == EXIT_CODES[kind] == 2
    assert issubclass(FormatError, InputError)


def test_an_option_of_another_dataset_is_refused(tmp_path: Path, capsys) -> None:
    out = tmp_path / "k.mcap"
    rc = main(["convert", "kitti", str(tmp_path), "-o", str(out), "--radar-cartesian", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "--radar-cartesian is an option of oxford, not of kitti" in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()
    rc = main(["convert", "oxford", str(tmp_path), "-o", str(out), "--cart-width", "1", "--quiet"])
    assert rc == 2 and "--cart-width 1: must be at least 2 pixels" in capsys.readouterr().err


def test_the_library_conversion_is_the_cli_conversion(tmp_path: Path) -> None:
    """convert() with typed settings writes the same bytes as `unloc convert` with the same options, and
    unloc/convert.json records the settings that shape the file."""
    from unloc_stream import ConvertSettings, convert
    from unloc_stream.datasets.oxford import OxfordSettings

    seq = tmp_path / "seq"
    write_oxford_sequence(seq, duration_s=0.5)
    by_cli, by_lib = tmp_path / "cli.mcap", tmp_path / "lib.mcap"
    assert main(["convert", "oxford", str(seq), "-o", str(by_cli), "--jobs", "0", "--quiet",
                 "--sensors", "radar,L1", "--radar-cartesian", "--cart-width", "64"]) == 0
    summary = convert("oxford", seq, by_lib, ConvertSettings(jobs=0, quiet=True, sensors="radar,L1"),
                      OxfordSettings(radar_cartesian=True, cart_width=64))
    assert by_lib.read_bytes() == by_cli.read_bytes()
    assert summary.samples > 0
    facts = json.loads(attachments(by_lib)["unloc/convert.json"])
    assert facts["options"]["cart_width"] == 64 and facts["options"]["radar_cartesian"] is True
    assert facts["sensors"] == ["radar", "L1"]
    rig = {s["name"]: s for s in facts["rig"]["sensors"]}
    assert set(rig) == {"radar", "velodyne_left"}
    assert rig["radar"]["modality"] == "radar" and rig["radar"]["topic"] == "/radar"
    assert rig["velodyne_left"]["modality"] == "lidar" and rig["velodyne_left"]["frame_id"] == "velodyne_left"
    assert all(s["rate_hz"] > 0 and len(s["extrinsics"]) == 7 for s in rig.values())
    with pytest.raises(ConfigError, match="its settings are OxfordSettings"):
        convert("oxford", seq, tmp_path / "x.mcap", ConvertSettings(), object())


def test_replay_settings_check_the_rate_once_and_travel_as_json(tmp_path: Path) -> None:
    from unloc_stream.live.replay import ReplaySettings

    with pytest.raises(ConfigError, match=r"--rate 0: must be > 0 \(or use --fast\)"):
        ReplaySettings(file="d.mcap", rate=0)
    with pytest.raises(ConfigError, match=r"--rate nan"):
        ReplaySettings(file="d.mcap", rate=float("nan"))
    assert ReplaySettings(file="d.mcap", rate=0, fast=True).fast
    s = ReplaySettings(file="d.mcap", topics=["/radar"], rate=0.5, preload=True, wait_for=["k/a"])
    path = tmp_path / "replay.json"
    path.write_text(s.to_json())
    assert ReplaySettings.from_json(path) == s
    path.write_text(json.dumps({"file": "d.mcap", "speed": 2}))
    with pytest.raises(ConfigError, match="not replay settings"):
        ReplaySettings.from_json(path)


def test_the_default_rig_gives_every_sensor_its_table_rate() -> None:
    SENSOR_MODALITY = dict(default_sensors().modalities)
    from unloc_stream.live.worker import nominal_rates
    from unloc_stream.mcap.schemas import topic_table
    from unloc_stream.rig import default_rig

    table = {e["topic"].lstrip("/"): e["rate_hz"] for e in topic_table()["topics"] if e.get("rate_hz")}
    rig = default_rig()
    assert set(rig.names()) == set(SENSOR_MODALITY)
    assert nominal_rates() == {s: table[s] for s in SENSOR_MODALITY}
    assert {s.name: s.modality for s in rig.sensors} == {s: str(m) for s, m in SENSOR_MODALITY.items()}


def test_worker_settings_check_themselves_and_travel_as_json(tmp_path: Path, capsys) -> None:
    from unloc_stream.live.worker_settings import WorkerSettings

    with pytest.raises(ConfigError, match=r"--name 'a/b': must be one key chunk"):
        WorkerSettings(model="m.pt", name="a/b")
    with pytest.raises(ConfigError, match=r"--pace C1: not among --sensors L1,R"):
        WorkerSettings(model="m.pt", sensors="L1,R", pace="C1")
    s = WorkerSettings(model="m.pt", sensors="L1,R", pace="R", max_age=0.5, threads=2, refine="none")
    assert s.chosen() == (("velodyne_left", "radar"), "radar")
    path = tmp_path / "worker.json"
    path.write_text(s.to_json())
    assert WorkerSettings.from_json(path) == s
    with pytest.raises(ConfigError, match="was not trained for velodyne_left"):
        s.check_trained_for(("radar",))
    assert main(["localize", "--quiet"]) == 2
    assert "give --model CKPT (or --settings FILE.json)" in capsys.readouterr().err


def test_record_settings_check_themselves_and_travel_as_json(tmp_path: Path) -> None:
    from unloc_stream.live.record_settings import RecordSettings

    with pytest.raises(ConfigError, match=r"--zstd-level 3 is for --compression zstd, not lz4"):
        RecordSettings(out="o.mcap", compression="lz4", zstd_level=3)
    with pytest.raises(ConfigError, match=r"--duration 0: must be > 0 seconds"):
        RecordSettings(out="o.mcap", duration=0)
    s = RecordSettings(out="o.mcap", topics=["/radar"], compression="zstd", zstd_level=5, idle_priority=True)
    path = tmp_path / "record.json"
    path.write_text(s.to_json())
    assert RecordSettings.from_json(path) == s
