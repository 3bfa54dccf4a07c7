"""Check that a converted or scored MCAP file's scene hangs together, and draw it.

Reads the file with the `mcap` package (not unloc's reader), builds the transform tree from /tf_static and
/tf as it goes, and checks that every message's frame_id resolves to `map` at its log time (a /tf parent
must have been given at or before it). `--png` renders a top-down and a side view in `map`: LiDAR points,
the ground-truth and estimated trajectories and the camera frusta.

Examples:
  python tools/scene_check.py drive.mcap
  python tools/scene_check.py drive.mcap scored.mcap --png docs/img/scene.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from unloc_core import geometry
from unloc_stream.mcap import foxglove_msgs as fm

ROOT = "map"


def _matrix(t, r) -> np.ndarray:
    return geometry.pose_to_matrix(np.array([t.x, t.y, t.z]), np.array([r.x, r.y, r.z, r.w]))


class Tree:
    """Transforms seen so far: static edges, and the dynamic edges' poses by time."""

    def __init__(self) -> None:
        self.static: dict[str, tuple[str, np.ndarray]] = {}
        self.dynamic: dict[str, tuple[str, list[int], list[np.ndarray]]] = {}

    def add(self, msg, static: bool) -> None:
        pose = _matrix(msg.translation, msg.rotation)
        if static:
            self.static[msg.child_frame_id] = (msg.parent_frame_id, pose)
        else:
            _, times, poses = self.dynamic.setdefault(msg.child_frame_id, (msg.parent_frame_id, [], []))
            times.append(msg.timestamp.seconds * 10**9 + msg.timestamp.nanos)
            poses.append(pose)

    def resolve(self, frame: str, t_ns: int) -> np.ndarray | None:
        """T_map_frame at t_ns (the latest dynamic pose at or before it); None where the chain breaks."""
        out = np.eye(4)
        for _ in range(64):
            if frame == ROOT:
                return out
            if frame in self.static:
                frame, pose = self.static[frame]
            elif frame in self.dynamic:
                parent, times, poses = self.dynamic[frame]
                k = int(np.searchsorted(times, t_ns, side="right")) - 1
                if k < 0:
                    return None
                frame, pose = parent, poses[k]
            else:
                return None
            out = pose @ out
        return None


def _decode(schema, channel, message):
    if channel.message_encoding == "json":
        return json.loads(message.data)
    if channel.message_encoding == "protobuf" and schema.name.startswith("foxglove."):
        return fm.message_class(schema.name).FromString(message.data)
    return None


def check(path: Path, scene: dict | None = None) -> list[str]:
    """Every message whose frame_id does not resolve to `map` at its log time (one line each, by topic)."""
    from mcap.reader import make_reader

    tree = Tree()
    last = 0
    bad: dict[str, tuple[int, str, int]] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            value = _decode(schema, channel, message)
            if value is None:
                continue
            if schema.name == fm.FRAME_TRANSFORM:
                tree.add(value, channel.topic == "/tf_static")
                last = message.log_time
                # A static transform holds at every time: its chain is checked once the file is read.
                frame = None if channel.topic == "/tf_static" else value.parent_frame_id
            else:
                frame = value.get("frame_id") if isinstance(value, dict) else getattr(value, "frame_id", None)
            if not frame:
                continue
            pose = tree.resolve(frame, message.log_time)
            if pose is None:
                first = bad.get(channel.topic, (message.log_time, frame, 0))
                bad[channel.topic] = (first[0], first[1], first[2] + 1)
            elif scene is not None:
                _collect(scene, channel.topic, schema.name, value, pose, message.log_time)
    for child in sorted(tree.static):
        if tree.resolve(child, last) is None:
            bad.setdefault("/tf_static", (last, child, 1))
    if scene is not None:
        scene["tree"] = tree
    return [f"{path}: {topic}: {n} message(s) whose frame {frame!r} does not resolve to {ROOT} "
            f"(the first at {t} ns)" for topic, (t, frame, n) in sorted(bad.items())]


def _collect(scene: dict, topic: str, schema: str, value, pose: np.ndarray, t: int) -> None:
    if schema == fm.POINT_CLOUD and len(scene.setdefault("clouds", [])) < 6:
        fields = {f.name: f for f in value.fields}
        dtype = np.dtype({"names": ["x", "y", "z"],
                          "formats": [fm.NUMERIC_TO_DTYPE[fields[a].type] for a in "xyz"],
                          "offsets": [fields[a].offset for a in "xyz"], "itemsize": value.point_stride})
        rec = np.frombuffer(value.data, dtype=dtype)
        pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float64)
        scene["clouds"].append(geometry.transform_points(pose, pts[:: max(1, len(pts) // 4000)]))
    elif schema == fm.FRAME_TRANSFORM and topic == "/tf":
        scene.setdefault("tracks", {}).setdefault((scene.get("file", ""), value.child_frame_id), []).append(
            (pose @ _matrix(value.translation, value.rotation))[:3, 3])
    elif schema == "foxglove.CameraCalibration" and value.frame_id not in scene.setdefault("frusta", {}):
        k = np.array(value.K).reshape(3, 3)
        corners = np.array([[0, 0, 1], [value.width, 0, 1], [value.width, value.height, 1],
                            [0, value.height, 1]], dtype=np.float64)
        rays = (np.linalg.inv(k) @ corners.T).T * 3.0  # 3 m deep
        scene["frusta"][value.frame_id] = geometry.transform_points(pose, np.vstack([[0, 0, 0], rays]))


def render(scene: dict, png: Path) -> None:
    """A top-down (x east, y north) and a side (x, z) view of the scene in `map`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    views = ((0, 1, "top (x east, y north)"), (0, 2, "side (x, z up)"))
    for ax, (i, j, name) in zip(axes, views, strict=True):
        for cloud in scene.get("clouds", []):
            ax.scatter(cloud[:, i], cloud[:, j], s=0.3, c="0.6", rasterized=True)
        for (file, child), points in sorted(scene.get("tracks", {}).items()):
            p = np.array(points)
            truth = child == "base_link"
            ax.plot(p[:, i], p[:, j], lw=3 if truth else 1, alpha=0.5 if truth else 1.0,
                    label=f"{'ground truth (base_link)' if truth else child}, {file}")
        for frame, f in scene.get("frusta", {}).items():
            for c in range(1, 5):
                ax.plot(f[[0, c], i], f[[0, c], j], c="tab:red", lw=0.8)
            ax.plot(f[[1, 2, 3, 4, 1], i], f[[1, 2, 3, 4, 1], j], c="tab:red", lw=0.8)
            ax.annotate(frame, f[0, [i, j]], fontsize=7, color="tab:red")
        ax.set_title(name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("map x (m)")
        ax.set_ylabel("map y (m)" if j == 1 else "map z (m)")
    axes[0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+", type=Path, help="converted or scored MCAP files")
    parser.add_argument("--png", type=Path, help="draw the scene of the files into this PNG")
    args = parser.parse_args(argv)
    scene: dict = {}
    problems = []
    for path in args.files:
        scene["file"] = path.name
        problems += check(path, scene if args.png else None)
    for line in problems:
        print(line, file=sys.stderr)
    if args.png:
        render(scene, args.png)
    if not problems:
        print(f"every frame_id resolves to {ROOT} in {', '.join(map(str, args.files))}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
