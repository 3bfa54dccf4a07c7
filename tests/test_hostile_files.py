"""Hostile files: small inputs that declare huge sizes (an MCAP chunk of 2 GiB, a 20000 × 20000 PNG, a PCD
of a billion points), dataset folders that name FIFOs, devices and files outside them, and the faults of
`unloc train` and `unloc score`. Each is refused with one line before anything large is allocated."""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import pytest

from unloc_stream.errors import UnlocError
from unloc_stream.rig import default_sensors

REPO = Path(__file__).resolve().parents[1]
GIB = 1 << 30


def _string(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def write_bomb(path: Path, compression: str, message_bytes: int, declared: int | None = None) -> int:
    """An MCAP file whose one chunk holds one message of `message_bytes` zero bytes (the chunk's header
    declares `declared` uncompressed bytes, by default the truth); its size in bytes."""
    magic = b"\x89MCAP0\r\n"
    message_head = struct.pack("<BQ", 5, 22 + message_bytes) + struct.pack("<HIQQ", 1, 0, 5, 5)
    # The message record's head and then its zeros: compress the head with the first block.
    if compression == "zstd":
        import zstandard

        comp = zstandard.ZstdCompressor(level=1).compressobj(size=len(message_head) + message_bytes)
        parts = [comp.compress(message_head)]
        block = bytes(1 << 20)
        parts += [comp.compress(block) for _ in range(message_bytes >> 20)]
        data = b"".join([*parts, comp.flush()])
    else:
        import lz4.frame

        comp = lz4.frame.LZ4FrameCompressor()
        block = bytes(1 << 20)
        parts = [comp.begin(), comp.compress(message_head)]
        parts += [comp.compress(block) for _ in range(message_bytes >> 20)]
        data = b"".join([*parts, comp.flush()])
    size = len(message_head) + message_bytes if declared is None else declared
    chunk = (struct.pack("<QQQI", 5, 5, size, 0) + _string(compression) + struct.pack("<Q", len(data))
             + data)
    body = b"".join([
        magic,
        _record(1, _string("") + _string("bomb")),
        _record(3, struct.pack("<H", 1) + _string("foxglove.RawImage") + _string("protobuf")
                + struct.pack("<I", 0)),
        _record(4, struct.pack("<HH", 1, 1) + _string("/mono_left") + _string("protobuf")
                + struct.pack("<I", 0)),
        _record(6, chunk),
        _record(15, struct.pack("<I", 0)),
        _record(2, struct.pack("<QQI", 0, 0, 0)),
        magic,
    ])
    path.write_bytes(body)
    return len(body)


# The peak RSS of this process's own memory: VmHWM starts again at exec, where ru_maxrss keeps the peak
# of the forked copy of the parent (the test process, hundreds of MB once torch is loaded).
PEAK_KB = "int(next(ln.split()[1] for ln in open('/proc/self/status') if ln.startswith('VmHWM:')))"
RUN_AND_MEASURE = f"""
import sys
from unloc_stream.cli.main import main
code = main(sys.argv[1:])
print(f"maxrss_kb={{{PEAK_KB}}}", file=sys.stderr)
sys.exit(code)
"""


def run_measured(*args: str, env: dict[str, str] | None = None, timeout: float = 60.0
                 ) -> tuple[int, str, str, int]:
    """`unloc ARGS` in a child: exit code, stdout, stderr without the measure, peak RSS in MB."""
    proc = subprocess.run([sys.executable, "-c", RUN_AND_MEASURE, *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env={**os.environ, **(env or {})})
    lines = proc.stderr.splitlines()
    rss = [int(ln.split("=")[1]) for ln in lines if ln.startswith("maxrss_kb=")]
    err = "\n".join(ln for ln in lines if not ln.startswith("maxrss_kb="))
    return proc.returncode, proc.stdout, err, (rss[0] // 1024 if rss else -1)


@pytest.fixture(scope="module")
def zstd_bomb(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("bomb") / "bomb.mcap"
    assert write_bomb(path, "zstd", 2 * GIB) < 200_000
    return path


def test_info_on_a_small_file_declaring_a_2_gib_message_costs_no_gigabytes(zstd_bomb: Path) -> None:
    """A 65 KB file's zstd chunk holds one 2 GiB message: `unloc info` cost 2 GB; now the chunk's
    declared size is checked against the record limit before anything is inflated."""
    code, out, err, rss_mb = run_measured("info", str(zstd_bomb))
    assert code == 2 and "Traceback" not in err
    assert "Chunk record at byte " in out + err and "more than the limit of 256 MB" in out + err, (out, err)
    assert "--max-record-mb or UNLOC_MAX_RECORD_MB" in out + err
    assert rss_mb < 400, rss_mb


def test_replay_refuses_the_same_file_before_gigabytes(zstd_bomb: Path) -> None:
    code, out, err, rss_mb = run_measured("replay", str(zstd_bomb), "--quiet", "--wait-subscribers", "0",
                                          "--prefix", "unloc/bomb", "--listen", "tcp/127.0.0.1:0")
    assert code == 2, (out, err)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines[-1].startswith(f"unloc replay: error: {zstd_bomb}: Chunk record at byte "), err
    assert "more than the limit of 256 MB" in lines[-1] and "Traceback" not in err
    assert rss_mb < 400, rss_mb


def test_the_record_limit_can_be_raised_by_option_and_variable(tmp_path: Path) -> None:
    """8 MB of message with a 5 MB limit: refused; with --max-record-mb 16 (or the variable) read."""
    path = tmp_path / "eight.mcap"
    write_bomb(path, "zstd", 8 << 20)
    code, out, err, _ = run_measured("info", str(path), env={"UNLOC_MAX_RECORD_MB": "5"})
    assert "more than the limit of 5 MB" in out + err, (out, err)
    for how in (["--max-record-mb", "16", "info", str(path)], ["info", str(path)]):
        code, out, err, _ = run_measured(*how, env={"UNLOC_MAX_RECORD_MB": "16"} if len(how) == 2 else None)
        assert code == 0 and "more than the limit" not in out + err, (how, out, err)
        assert "/mono_left" in out
    code, out, err, _ = run_measured("info", str(path), env={"UNLOC_MAX_RECORD_MB": "lots"})
    assert code == 2
    assert err.strip() == "unloc info: error: UNLOC_MAX_RECORD_MB='lots': must be a positive number"


def test_an_lz4_chunk_is_inflated_no_further_than_its_declared_size(tmp_path: Path) -> None:
    """An lz4 chunk that declares 1 KB and holds 512 MiB was inflated whole before the sizes were compared."""
    from unloc_stream.mcap.reader import McapReader

    path = tmp_path / "lz4.mcap"
    write_bomb(path, "lz4", 512 << 20, declared=1024)
    _code, out, err, rss_mb = run_measured("info", str(path))
    assert "decompresses to more than the 1024 bytes its header says" in out + err, (out, err)
    assert rss_mb < 250, rss_mb
    with McapReader(path, tolerate_damage=True) as reader:
        assert list(reader.messages()) == []
        assert "decompresses to more than the 1024 bytes" in str(reader.damage)


def test_a_zstd_frame_declaring_another_size_than_its_chunk_is_refused_unread(tmp_path: Path) -> None:
    from unloc_stream.mcap.reader import McapReader

    path = tmp_path / "liar.mcap"
    write_bomb(path, "zstd", 64 << 20, declared=4096)
    with McapReader(path, tolerate_damage=True) as reader:
        assert list(reader.messages()) == []
    assert "its zstd frame declares 67108895 bytes, its header 4096" in str(reader.damage)


def _png(width: int, height: int) -> bytes:
    """A grey 8-bit PNG of zeros, compressed a row at a time."""
    def chunk(kind: bytes, payload: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + payload))
        return struct.pack(">I", len(payload)) + kind + payload + crc

    comp = zlib.compressobj(9)
    row = bytes(width + 1)
    idat = b"".join([*(comp.compress(row) for _ in range(height)), comp.flush()])
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


PNG_BOMB = f"""
import sys
from unloc_stream.errors import UnlocError
from unloc_stream.datasets.png_gray import decode_png_gray
data = open(sys.argv[1], "rb").read()
try:
    decode_png_gray(data, "mono_left/1.png")
    print("decoded")
except UnlocError as exc:
    print(exc)
print({PEAK_KB} // 1024)
"""


def test_a_20000_by_20000_png_of_400_kb_is_refused_before_it_is_inflated(tmp_path: Path) -> None:
    path = tmp_path / "huge.png"
    path.write_bytes(_png(20000, 20000))
    assert path.stat().st_size < 600_000
    out = subprocess.run([sys.executable, "-c", PNG_BOMB, str(path)], capture_output=True, text=True,
                         timeout=60, cwd=REPO).stdout.splitlines()
    assert out[0] == ("mono_left/1.png: image of 20000 × 20000 pixels, more than the limit of 64 megapixels "
                      "(raise it with --max-image-mpix or UNLOC_MAX_IMAGE_MPIX if the input is trusted)")
    assert int(out[1]) < 250, out


def test_a_raw_image_declaring_more_pixels_than_the_limit_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    from unloc_stream.mcap import foxglove_msgs as fm
    from unloc_stream.mcap.decode import decode_raw_image

    img = fm.message_class("foxglove.RawImage")(width=5000, height=4000, step=5000, encoding="mono8",
                                                 data=bytes(5000 * 4000))
    monkeypatch.setenv("UNLOC_MAX_IMAGE_MPIX", "10")
    with pytest.raises(UnlocError, match="image of 5000 × 4000 pixels, more than the limit of 10 megapixels"):
        decode_raw_image(img, "/mono_left at log time 5")
    monkeypatch.setenv("UNLOC_MAX_IMAGE_MPIX", "20")
    assert decode_raw_image(img, "/mono_left at log time 5").image.shape == (4000, 5000)


def test_a_pcd_declaring_a_billion_points_is_refused_before_decoding() -> None:
    from unloc_stream.datasets.pcd import read_pcd

    header = (b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000000\nHEIGHT 1\n"
              b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1000000000\nDATA binary_compressed\n")
    data = header + struct.pack("<II", 8, 12_000_000_000 % 2**32) + bytes(8)
    with pytest.raises(UnlocError, match=r"scan\.pcd: 1000000000 points, more than the limit of 16000000"):
        read_pcd(data, "scan.pcd")


def test_zenoh_takes_no_message_larger_than_the_record_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    from unloc_stream.live.config import ZenohOptions, build_config

    key = "transport/link/rx/max_message_size"
    assert json.loads(build_config(ZenohOptions()).get_json(key)) == 256_000_000
    monkeypatch.setenv("UNLOC_MAX_RECORD_MB", "2")
    assert json.loads(build_config(ZenohOptions()).get_json(key)) == 2_000_000


def _convert(*args: str, timeout: float = 60.0) -> tuple[int, str]:
    """`unloc convert ARGS` in a child (a FIFO must not hang the test): exit code and stderr."""
    proc = subprocess.run([sys.executable, "-m", "unloc_stream", "convert", *args, "--jobs", "0", "--quiet"],
                          capture_output=True, text=True, timeout=timeout, cwd=REPO)
    return proc.returncode, proc.stderr


@pytest.fixture()
def kitti(tmp_path: Path) -> Path:
    sys.path.insert(0, str(REPO))
    from tools.fixtures.kitti import write_kitti_sequence

    return write_kitti_sequence(tmp_path / "dataset", frames=4, points=50).root


@pytest.fixture()
def oxford(tmp_path: Path) -> Path:
    sys.path.insert(0, str(REPO))
    from tools.fixtures.oxford_sequence import write_oxford_sequence

    seq = tmp_path / "seq"
    write_oxford_sequence(seq, duration_s=0.6, sensors=("radar",), with_gps=False, with_vo=False,
                          with_radar_odometry=False)
    return seq


def test_a_frame_that_is_a_fifo_or_a_link_to_a_device_is_refused_at_once(oxford: Path, tmp_path: Path
                                                                          ) -> None:
    """A radar frame that is a FIFO hung the conversion; one that links to /dev/zero read forever."""
    frames = sorted((oxford / "radar").glob("*.png"))
    fifo, device = frames[0], frames[1]
    saved = fifo.read_bytes()
    fifo.unlink()
    os.mkfifo(fifo)
    out = tmp_path / "o.mcap"
    code, err = _convert("oxford", str(oxford), "-o", str(out), timeout=30)
    assert code == 2 and err.strip().splitlines() == [
        f"unloc convert: error: {fifo}: a FIFO (named pipe), not a regular file"], err
    assert not out.exists() and not Path(f"{out}.partial").exists()
    fifo.unlink()
    fifo.write_bytes(saved)
    device.unlink()
    device.symlink_to("/dev/zero")
    code, err = _convert("oxford", str(oxford), "-o", str(out), timeout=30)
    assert code == 2 and err.strip().splitlines() == [
        f"unloc convert: error: {device}: leads to /dev/zero, outside {oxford} (the converter reads only "
        f"files inside the dataset folder; --follow-links reads it)"], err
    code, err = _convert("oxford", str(oxford), "-o", str(out), "--follow-links", timeout=30)
    assert code == 2 and err.strip().splitlines() == [
        f"unloc convert: error: {device}: a character device, not a regular file"], err
    assert not out.exists()


def test_a_link_to_a_file_out_of_the_folder_is_refused(kitti: Path, tmp_path: Path) -> None:
    """It embedded the file it leads to; now that takes --follow-links."""
    scan = kitti / "velodyne" / "000002.bin"
    secret = tmp_path / "secret.bin"
    secret.write_bytes(scan.read_bytes())
    out = tmp_path / "k.mcap"
    scan.unlink()
    scan.symlink_to(secret)
    code, err = _convert("kitti", str(kitti), "-o", str(out))
    assert code == 2 and err.strip().splitlines() == [
        f"unloc convert: error: {scan}: leads to {secret}, outside {kitti} (the converter reads only files "
        f"inside the dataset folder; --follow-links reads it)"], err
    assert not out.exists()
    code, err = _convert("kitti", str(kitti), "-o", str(out), "--follow-links")
    assert code == 0 and out.is_file(), err
    inside = kitti / "velodyne" / "copy.bin"
    inside.write_bytes(secret.read_bytes())
    scan.unlink()
    scan.symlink_to(inside)  # a link within the folder is fine
    code, err = _convert("kitti", str(kitti), "-o", str(out), "--force")
    assert code == 0, err


def test_an_empty_scan_is_refused_or_left_out_with_skip_bad(kitti: Path, tmp_path: Path) -> None:
    from unloc_stream.mcap.reader import McapReader

    scan = kitti / "velodyne" / "000003.bin"
    scan.write_bytes(b"")
    out = tmp_path / "k.mcap"
    code, err = _convert("kitti", str(kitti), "-o", str(out))
    assert code == 2 and err.strip().splitlines() == [
        f"unloc convert: error: {scan}: an empty file (0 bytes), not a lidar frame"], err
    code, err = _convert("kitti", str(kitti), "-o", str(out), "--skip-bad")
    assert code == 0, err
    with McapReader(out) as reader:
        assert {c.topic: c.count for c in reader.channels()}["/lidar"] == 3


def test_an_ins_csv_that_is_a_folder_is_refused_not_taken_for_absent(oxford: Path, tmp_path: Path) -> None:
    ins = oxford / "gps" / "ins.csv"
    ins.unlink()
    ins.mkdir()
    code, err = _convert("oxford", str(oxford), "-o", str(tmp_path / "o.mcap"))
    assert code == 2 and err.strip().splitlines() == [
        f"unloc convert: error: {ins}: a folder, not a regular file"], err


# --- unloc train and unloc score: one line, no traceback ---------------------------------------------

@pytest.fixture(scope="module")
def drives(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A small drive, a tiny checkpoint, and copies of the drive with one fault each."""
    import numpy as np
    import torch

    sys.path.insert(0, str(REPO))
    from tools.fixtures.sample_mcap import TINY_CONFIG, trajectory, write_drive
    from unloc_core.checkpoint import save_checkpoint
    from unloc_core.config import preset
    from unloc_core.model import UnLoc
    from unloc_core.normalize import PoseNormalizer
    from unloc_stream.mcap import foxglove_msgs as fm
    from unloc_stream.mcap.reader import McapReader
    from unloc_stream.mcap.writer import McapWriter

    d = tmp_path_factory.mktemp("faults")
    sensors = ("velodyne_left", "mono_left")
    drive = write_drive(d / "drive.mcap", n_samples=8, sensors=sensors)
    (d / "tiny.json").write_text(json.dumps(TINY_CONFIG))
    torch.manual_seed(0)
    _, pos, _ = trajectory(8, 0, 1)
    model = d / "model.pt"
    chosen = default_sensors().subset(sensors)
    save_checkpoint(model, UnLoc(preset("small", **TINY_CONFIG), chosen), PoseNormalizer.fit(pos), chosen)

    def copy(name: str, topic: str, change) -> Path:
        out, done = d / f"{name}.mcap", []
        with McapReader(drive) as r, McapWriter(out) as w:
            for m in r.messages():
                data = m.data
                if m.topic == topic and not done:
                    data = change(m)
                    done.append(m.log_time_ns)
                w.write_raw(m.topic, m.schema_name, m.message_encoding, m.schema_encoding, m.schema_data,
                            data, m.log_time_ns, m.publish_time_ns, m.sequence)
        return out

    def nan_pose(m) -> bytes:
        obj = json.loads(m.data)
        obj["pose"]["position"]["x"] = float("nan")
        return json.dumps(obj).encode()

    def empty_image(m) -> bytes:
        return fm.raw_image(np.zeros((0, 0), np.uint8), "bayer_rggb8", m.log_time_ns,
                            "mono_left").SerializeToString()

    return {"dir": d, "drive": drive, "config": d / "tiny.json", "model": model,
            "nan": copy("nan", "/unloc/samples", nan_pose), "empty": copy("empty", "/mono_left", empty_image)}


def _train(drives: dict[str, Path], file: Path, out: Path, *extra: str) -> list[str]:
    return ["train", str(file), "-o", str(out), "--config", str(drives["config"]), "--epochs", "1",
            "--batch-size", "4", "--threads", "1", "--workers", "0", "-q", *extra]


@pytest.mark.parametrize("fault, place", [
    ("nan", "/unloc/samples message at log time 1547131046007000000 (sample 0): the pose is not 3 finite "
            "coordinates and a finite, non-zero quaternion"),
    ("empty", "/mono_left at 1547131046003000000 ns: image of 0 × 0 pixels: no image (at least 2 × 2 is "
              "needed)"),
], ids=["NaN pose", "0x0 image"])
def test_train_and_score_say_a_bad_sample_in_one_line(drives: dict[str, Path], fault: str, place: str,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    from unloc_stream.cli.main import main

    d = drives["dir"]
    assert main(_train(drives, drives[fault], d / f"{fault}.pt", "--no-cache")) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"unloc train: error: {drives[fault]}: "), err
    assert place in err[0]
    assert not (d / f"{fault}.pt").exists()
    args = ["score", str(drives[fault]), "--model", str(drives["model"]), "--report", str(d / f"r-{fault}"),
            "--threads", "1", "-q"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"unloc score: error: {drives[fault]}: "), err
    assert place in err[0]
    assert not (d / f"r-{fault}").exists()


FSIZE_RUN = """
import resource, sys
if __name__ == "__main__":
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), resource.RLIM_INFINITY))
    from unloc_stream.cli.main import main
    sys.exit(main(sys.argv[2:]))
"""


def _full_disk(limit: int, where: Path, *args: str) -> tuple[int, str]:
    """`unloc ARGS` in a child whose files may not grow past `limit` bytes (a full disk); the script is a
    file, as the decoder processes it spawns import their parent's main module again."""
    path = where / "fsize_run.py"
    path.write_text(FSIZE_RUN)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, str(path), str(limit), *args], capture_output=True, text=True,
                          timeout=120, cwd=REPO, env=env)  # this checkout's code, not an installed one
    return proc.returncode, proc.stderr


def test_train_on_a_full_disk_goes_on_without_the_cache_and_leaves_no_partial(drives: dict[str, Path]
                                                                              ) -> None:
    """The cache (430 KB here) and the checkpoint (2.7 MB) both meet a 200 KB file-size limit: the cache
    is optional, so training goes on; the checkpoint is one line and no `.partial` stays."""
    d = drives["dir"]
    out, cache = d / "full.pt", d / "cache-full"
    code, err = _full_disk(200_000, d, *_train(drives, drives["drive"], out, "--cache-dir", str(cache)))
    lines = err.strip().splitlines()
    assert code == 2 and "Traceback" not in err, err
    assert lines == [
        f"unloc: warning: {cache}: the prepared inputs of drive.mcap were not cached (File too large); going "
        f"on without the cache",
        f"unloc train: error: {out}: cannot write the checkpoint: the write stopped short (the disk is full, "
        f"or a file-size limit was reached)"], err
    assert sorted(p.name for p in d.iterdir() if p.name.startswith("full")) == []
    assert list(cache.iterdir()) == []


def test_score_on_a_full_disk_under_report_is_one_line_and_leaves_neither_output(drives: dict[str, Path]
                                                                                 ) -> None:
    d = drives["dir"]  # the scored file (its JSON schemas included) fits in 30 kB, the report's plots do not
    code, err = _full_disk(30_000, d, "score", str(drives["drive"]), "--model", str(drives["model"]),
                           "--report", str(d / "rep-full"), "-o", str(d / "scored-full.mcap"), "--threads",
                           "1", "-q")
    assert code == 2 and err.strip().splitlines() == [
        f"unloc score: error: {d / 'rep-full'}: cannot write the report: File too large; "
        f"nothing written"], err
    assert not [p for p in d.iterdir() if "full" in p.name and p.name != "cache-full"]


def test_recorded_worker_names_that_are_no_file_names_get_safe_report_files(drives: dict[str, Path]) -> None:
    """A recorded estimate topic with `/` in it (`../..` wrote outside the report) or a worker name too
    long for a file name made `unloc score --report` raise; the report names its files safely."""
    from unloc_stream.cli.main import main
    from unloc_stream.mcap.reader import McapReader
    from unloc_stream.mcap.writer import McapWriter

    d = drives["dir"]
    scored = d / "scored.mcap"
    assert main(["score", str(drives["drive"]), "--model", str(drives["model"]), "-o", str(scored),
                 "--threads", "1", "-q"]) == 0
    names = {"/unloc/estimate/L1": "a/../../escape", "/unloc/estimate/C1": "w" * 300}
    recorded = d / "recorded.mcap"
    with McapReader(scored) as r, McapWriter(recorded) as w:
        for m in r.messages():
            topic = "/unloc/estimate/" + names[m.topic] if m.topic in names else m.topic
            w.write_raw(topic, m.schema_name, m.message_encoding, m.schema_encoding, m.schema_data, m.data,
                        m.log_time_ns, m.publish_time_ns, m.sequence)
    report = d / "rep-names"
    assert main(["score", str(recorded), "--report", str(report)]) == 0
    doc = json.loads((report / "report.json").read_text())
    assert set(names.values()) <= set(doc["combinations"])
    files = {p.name for p in report.iterdir()}
    assert files == set(doc["files"])
    assert all(len(f) < 100 and "/" not in f for f in files)
    assert {f for f in files if f.startswith("estimate_a_.._.._escape-")} and not (d / "escape.tum").exists()


@pytest.mark.parametrize("change, why", [
    (lambda e: e["pose"]["position"].update(x=float("nan")), "not finite"),
    (lambda e: e.update(timestamp_ns="soon"), "invalid literal for int()"),
], ids=["NaN position", "time a string"])
def test_a_recorded_estimate_that_is_malformed_is_one_line(drives: dict[str, Path], change, why: str,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    """A NaN position went into the report's statistics; a string time raised ValueError."""
    from unloc_stream.cli.main import main
    from unloc_stream.mcap.reader import McapReader
    from unloc_stream.mcap.writer import McapWriter

    d = drives["dir"]
    scored = d / "scored-est.mcap"
    if not scored.exists():
        assert main(["score", str(drives["drive"]), "--model", str(drives["model"]), "-o", str(scored),
                     "--threads", "1", "-q"]) == 0
    bad, done = d / "bad-est.mcap", []
    with McapReader(scored) as r, McapWriter(bad) as w:
        for m in r.messages():
            data = m.data
            if m.topic == "/unloc/estimate/fused" and not done:
                est = json.loads(data)
                change(est)
                data = json.dumps(est).encode()
                done.append(m.log_time_ns)
            w.write_raw(m.topic, m.schema_name, m.message_encoding, m.schema_encoding, m.schema_data, data,
                        m.log_time_ns, m.publish_time_ns, m.sequence)
    capsys.readouterr()
    assert main(["score", str(bad), "--report", str(d / "rep-bad-est")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        f"unloc score: error: {bad}: /unloc/estimate/fused at log time {done[0]}: malformed "
        f"unloc.PoseEstimate") and why in err[0], err
    assert not (d / "rep-bad-est").exists()


def test_replay_refuses_a_time_no_receiver_takes(tmp_path: Path) -> None:
    """MCAP times are u64, the wire's 0..2^63-1: a file's time beyond it was published and then refused
    by every receiver, one by one."""
    import numpy as np

    from unloc_stream.mcap import foxglove_msgs as fm
    from unloc_stream.mcap.writer import McapWriter

    path = tmp_path / "late.mcap"
    late = 2**63 + 5
    img = np.zeros((4, 4), np.uint8)
    with McapWriter(path) as w:
        w.write("/mono_left", "foxglove.RawImage", fm.raw_image(img, "bayer_rggb8", 5, "mono_left"), 5)
        w.write("/mono_left", "foxglove.RawImage", fm.raw_image(img, "bayer_rggb8", 6, "mono_left"), late)
    code, _out, err, _ = run_measured("replay", str(path), "--quiet", "--fast", "--wait-subscribers", "0",
                                     "--prefix", "unloc/late", "--listen", "tcp/127.0.0.1:0")
    assert code == 2 and err.strip().splitlines()[-1] == (
        f"unloc replay: error: {path}: /mono_left: message at log time {late} (publish time {late}): beyond "
        f"2^63-1 ns, which no receiver takes; not sent"), err


def test_json_nested_too_deeply_is_one_line_not_a_recursion_error() -> None:
    from unloc_stream.mcap.decode import decode
    from unloc_stream.mcap.reader import RawMessage

    msg = RawMessage("/unloc/estimate/x", "unloc.PoseEstimate", "jsonschema", "json", 5, 5, 0, b"[" * 200_000)
    with pytest.raises(UnlocError, match=r"^/unloc/estimate/x at log time 5: invalid JSON message: nested "
                                         r"too deeply$"):
        decode(msg)


def test_the_recorder_bounds_the_topics_that_wait_for_a_schema(tmp_path: Path) -> None:
    """Samples of topics nobody announces wait for their schema; a peer inventing topics cannot make the
    recorder ask for more than MAX_PENDING_TOPICS of them, nor hold more than its queue's bytes."""
    from unloc_stream.live.recorder import MAX_PENDING_TOPICS, Recorder, _Incoming
    from unloc_stream.live.wire import WireTimes
    from unloc_stream.mcap.writer import McapWriter
    from unloc_stream.progress import Progress

    rec = Recorder(None, "unloc/t", tmp_path / "r.mcap", progress=False)
    n = MAX_PENDING_TOPICS + 10
    for i in range(n):
        topic = f"/invented/{i}"
        times = WireTimes(5, 5, 0, topic, 1)
        assert rec._admit(f"unloc/t{topic}", b"x" * 100, times, None)  # as the Zenoh callback does
        rec._queue.put(_Incoming(f"unloc/t{topic}", b"x" * 100, times.pack(),
                                 encoding="application/json;unloc.PoseEstimate", times=times))
    with McapWriter(tmp_path / "r.mcap") as writer:
        rec._drain(writer, Progress("r", enabled=False), block_s=0.0)
        assert len(rec._pending) == MAX_PENDING_TOPICS and rec.stats.no_schema == 10
        assert rec._queued_bytes == MAX_PENDING_TOPICS * 100
