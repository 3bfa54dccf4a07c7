"""One drive through the town, written as an Oxford Radar RobotCar sequence folder.

`DriveSpec` fixes everything (seed, route, duration, sizes); the same spec gives the same bytes.
Frames are rendered by a pool of spawned worker processes; the folder is built under a `.partial`
name and renamed when complete, so a failed run leaves nothing that looks finished.
"""

from __future__ import annotations

import json
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from tools.fixtures.oxford import (
    write_bayer_png,
    write_camera_model,
    write_radar_png,
    write_timestamps,
    write_velodyne_bin,
    write_velodyne_png,
)
from tools.synth import camera, lidar, navigation, radar
from tools.synth.rig import CAMERAS, G_CAMERA_IMAGE, LIDARS, MONO_FOCAL_PX_AT_1024
from tools.synth.route import Trajectory, make_trajectory
from tools.synth.town import Town, build_town, drive_objects, stable_hash
from unloc_stream.progress import Progress

SENSOR_CODES = {"radar": 1, "velodyne_left": 2, "velodyne_right": 3, "mono_left": 4, "mono_right": 5,
                "mono_rear": 6, "ins": 7, "gps": 8, "vo": 9, "light": 10, "motion": 11}
LEAD_IN_S = 1.0          # INS starts this long before the first sensor frame and ends after the last
MONO_PERIOD_US = 90_090  # 11.1 Hz
STEREO_PERIOD_US = 62_500
INS_PERIOD_US = 20_000
LIDAR_PERIOD_US = 50_000


@dataclass(frozen=True)
class DriveSpec:
    """Everything that determines a generated drive."""

    seed: int
    drive: str
    duration_s: float
    route: str = "outer"
    start_m: float = 0.0
    image_width: int = 128
    image_height: int = 128
    lidar_columns: int = 360
    lidar_format: str = "png"
    start_us: int | None = None
    sensors: tuple[str, ...] = field(default=("radar", *LIDARS, *CAMERAS))

    def start_time_us(self) -> int:
        """The drive's first INS time: given, or a January 2019 daytime picked by seed and drive."""
        if self.start_us is not None:
            return int(self.start_us)
        h = stable_hash("start", self.seed, self.drive)
        day = datetime(2019, 1, 10 + h % 10, 9 + (h >> 8) % 7, (h >> 16) % 60, (h >> 24) % 60, tzinfo=UTC)
        return int(day.timestamp()) * 1_000_000 + (h >> 32) % 1_000_000

    def sequence_name(self) -> str:
        """The folder name a download of this drive would have: YYYY-MM-DD-HH-MM-SS-radar-oxford-10k."""
        t = datetime.fromtimestamp(self.start_time_us() / 1e6, tz=UTC)
        return t.strftime("%Y-%m-%d-%H-%M-%S") + "-radar-oxford-10k"

    def validate(self) -> None:
        """ValueError naming the bad parameter."""
        if self.duration_s <= 0:
            raise ValueError(f"duration must be positive, got {self.duration_s}")
        if self.lidar_columns <= 0 or self.lidar_columns % 12:
            raise ValueError(f"--lidar-columns must be a positive multiple of 12, got {self.lidar_columns}")
        if self.image_width < 2 or self.image_height < 2 or self.image_width % 2 or self.image_height % 2:
            raise ValueError(f"image size must be even, got {self.image_width}x{self.image_height}")
        if self.lidar_format not in ("png", "bin", "both"):
            raise ValueError(f"--lidar-format must be png, bin or both, got {self.lidar_format!r}")
        unknown = set(self.sensors) - {"radar", *LIDARS, *CAMERAS}
        if unknown:
            raise ValueError(f"unknown sensors {sorted(unknown)}")


def rng_for(spec: DriveSpec, stream: str, index: int = 0) -> np.random.Generator:
    """The random stream of one frame: independent of which process renders it."""
    return np.random.default_rng([spec.seed, stable_hash(spec.drive) & 0xFFFFFFFF, SENSOR_CODES[stream],
                                  index])


@dataclass
class World:
    """The town with this drive's objects, the car's motion and the light, built once per process."""

    town: Town
    traj: Trajectory
    light: camera.Lighting


def build_world(spec: DriveSpec) -> World:
    """Town, trajectory and lighting of a drive."""
    town = drive_objects(build_town(spec.seed), spec.drive)
    h = stable_hash("motion", spec.seed, spec.drive)
    rng = rng_for(spec, "motion")
    traj = make_trajectory(town, spec.route, spec.duration_s + 2 * LEAD_IN_S + 1, start_m=spec.start_m,
                           cruise_mps=float(rng.uniform(7.5, 9.5)), lane_offset=float(rng.uniform(1.8, 2.3)),
                           seed=h & 0xFFFFFFFF)
    return World(town, traj, camera.lighting_for(rng_for(spec, "light")))


def schedule(spec: DriveSpec) -> dict[str, np.ndarray]:
    """Frame times (µs) of every stream: INS, GPS and VO rows, radar scan starts, LiDAR sweep starts
    and camera exposures. Sensors run from LEAD_IN_S after the INS start to duration later."""
    t0 = spec.start_time_us()
    first, last = t0 + int(LEAD_IN_S * 1e6), t0 + int((LEAD_IN_S + spec.duration_s) * 1e6)
    out: dict[str, np.ndarray] = {}

    def periodic(stream: str, start: int, end: int, period: int, jitter: int) -> np.ndarray:
        rng = rng_for(spec, stream, 1_000_000)
        n = max(1, int((end - start) // period) + 1)
        times = start + period * np.arange(n) + rng.integers(-jitter, jitter + 1, n)
        return np.unique(times[times <= end]).astype(np.int64)

    out["ins"] = periodic("ins", t0, last + int(LEAD_IN_S * 1e6), INS_PERIOD_US, 30)
    out["gps"] = periodic("gps", t0, last + int(LEAD_IN_S * 1e6), 200_000, 500)
    out["vo"] = periodic("vo", first, last, STEREO_PERIOD_US, 60)
    phase = rng_for(spec, "radar", 1_000_001)
    out["radar"] = periodic("radar", first + int(phase.integers(0, 250_000)),
                            last - radar.SCAN_PERIOD_US, radar.SCAN_PERIOD_US, 150)
    for name in (*LIDARS, *CAMERAS):
        ph = rng_for(spec, name, 1_000_001)
        period = LIDAR_PERIOD_US if name in LIDARS else MONO_PERIOD_US
        end = last - (LIDAR_PERIOD_US if name in LIDARS else 0)
        out[name] = periodic(name, first + int(ph.integers(0, period)), end, period,
                             20 if name in LIDARS else 150)
    return out


_WORLD: World | None = None
_SPEC: DriveSpec | None = None


def _init_worker(spec: DriveSpec) -> None:
    """Build the drive's world once in each render process."""
    global _WORLD, _SPEC
    _SPEC, _WORLD = spec, build_world(spec)


def lidar_columns(spec: DriveSpec, sensor: str, start_us: int, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-column µs times and azimuths (rad) of one sweep; sweeps start at a fixed azimuth per sensor."""
    n = spec.lidar_columns
    times = start_us + np.round(np.arange(n) * (LIDAR_PERIOD_US / n)).astype(np.int64)
    rng = rng_for(spec, sensor, index)
    theta0 = (0.0 if sensor == "velodyne_left" else np.pi / 7) + rng.normal(0, 0.2 * 2 * np.pi / n)
    return times, np.mod(theta0 + 2 * np.pi * np.arange(n) / n, 2 * np.pi)


def render_frame(spec: DriveSpec, world: World, root: Path, sensor: str, index: int,
                 start_us: int) -> tuple[int, int]:
    """Render and write one frame; returns (file timestamp µs, bytes written)."""
    t0 = spec.start_time_us()
    rng = rng_for(spec, sensor, index)
    if sensor == "radar":
        stamps = radar.azimuth_times(start_us, rng)
        fft = radar.scan(world.town, world.traj, stamps, t0, rng)
        path = root / "radar" / f"{int(stamps[0])}.png"
        write_radar_png(path, stamps, radar.encoder_values(), fft)
        return int(stamps[0]), path.stat().st_size
    if sensor in LIDARS:
        times, az = lidar_columns(spec, sensor, start_us, index)
        ranges, inten = lidar.sweep(world.town, world.traj, sensor, (times - t0) / 1e6, az, rng)
        size = 0
        if spec.lidar_format in ("png", "both"):
            path = root / sensor / f"{int(times[0])}.png"
            write_velodyne_png(path, ranges, inten, az, times)
            size += path.stat().st_size
        if spec.lidar_format in ("bin", "both"):
            # The .bin holds what the SDK decodes from the raw scan: quantise like the PNG first.
            q_r = np.round(ranges / 0.002) * 0.002
            q_az = np.round(az * 36000 / (2 * np.pi)) % 36000 * (2 * np.pi / 36000)
            path = root / sensor / f"{int(times[0])}.bin"
            write_velodyne_bin(path, lidar.to_points(q_r, inten, q_az))
            size += path.stat().st_size
        return int(times[0]), size
    rgb = camera.render(world.town, world.traj, sensor, (start_us - t0) / 1e6, spec.image_width,
                        spec.image_height, world.light, rng)
    path = root / sensor / f"{int(start_us)}.png"
    write_bayer_png(path, rgb, "rggb")
    return int(start_us), path.stat().st_size


def _render_batch(root: str, items: list[tuple[str, int, int]]) -> list[tuple[str, int, int, int]]:
    """Render (sensor, index, start µs) items in a worker; returns (sensor, index, file µs, bytes)."""
    assert _SPEC is not None and _WORLD is not None
    out = []
    for sensor, index, start in items:
        ts, size = render_frame(_SPEC, _WORLD, Path(root), sensor, index, start)
        out.append((sensor, index, ts, size))
    return out


def generate(spec: DriveSpec, out_dir: Path, workers: int = 2, force: bool = False,
             progress: Progress | None = None) -> Path:
    """Write the drive's sequence folder under out_dir and return its path."""
    spec.validate()
    final = Path(out_dir) / spec.sequence_name()
    if final.exists() and not force:
        raise FileExistsError(f"{final} already exists (use --force to replace it)")
    partial = final.with_name("." + final.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    try:
        _write_all(spec, partial, workers, progress)
        (Path(out_dir) / (final.name + ".synth.json")).write_text(json.dumps(
            {"generator": "tools/synth", **asdict(spec), "start_us": spec.start_time_us()}, indent=1) + "\n")
        if final.exists():
            shutil.rmtree(final)
        partial.rename(final)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    return final


def _write_all(spec: DriveSpec, root: Path, workers: int, progress: Progress | None) -> None:
    """Navigation files first, then every sensor frame (in time order, in batches), then timestamps."""
    world = build_world(spec)
    times = schedule(spec)
    t0 = spec.start_time_us()
    navigation.write_ins(root / "gps" / "ins.csv", world.traj, times["ins"], t0)
    navigation.write_gps(root / "gps" / "gps.csv", world.traj, times["gps"], t0, rng_for(spec, "gps"))
    navigation.write_vo(root / "vo" / "vo.csv", world.traj, times["vo"], t0, rng_for(spec, "vo"))
    items = [(s, i, int(t)) for s in spec.sensors for i, t in enumerate(times[s])]
    items.sort(key=lambda it: it[2])
    stamps: dict[str, dict[int, int]] = {s: {} for s in spec.sensors}
    batch = 6
    batches = [items[i:i + batch] for i in range(0, len(items), batch)]

    def done(results: list[tuple[str, int, int, int]]) -> None:
        for sensor, index, ts, size in results:
            stamps[sensor][index] = ts
            if progress is not None:
                progress.update(1, size)

    if workers <= 1:
        _init_worker(spec)
        for b in batches:
            done(_render_batch(str(root), b))
    else:
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn"), initializer=_init_worker,
                                 initargs=(spec,)) as pool:
            for results in pool.map(_render_batch, [str(root)] * len(batches), batches):
                done(results)
    for sensor in spec.sensors:
        write_timestamps(root / f"{sensor}.timestamps", [stamps[sensor][i] for i in sorted(stamps[sensor])])
    write_pinhole_models(root / "models", [c for c in CAMERAS if c in spec.sensors], spec.image_width,
                         spec.image_height)


def write_pinhole_models(directory: Path, cameras: list[str], width: int, height: int) -> None:
    """The synthetic cameras' pinhole models in the SDK's `models/<camera>.txt` form (`unloc convert oxford
    --models DIR` gives them to foxglove.CameraCalibration): focal length as rendered, the principal point
    at the image centre (pixel centres at integer coordinates)."""
    f = MONO_FOCAL_PX_AT_1024 * width / 1024.0
    for name in cameras:
        write_camera_model(directory, name, f, f, width / 2 - 0.5, height / 2 - 0.5, G_CAMERA_IMAGE)
