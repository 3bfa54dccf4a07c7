"""`unloc export ros2`: an MCAP file of this project as a ROS 2 bag, a rosbag2 folder (one MCAP file with
ros2msg schemas and CDR messages, and its metadata.yaml) that `ros2 bag play`, rosbags and the MCAP tools
read. Each message becomes its ROS 2 counterpart as mcap/ros2_types.py maps it; /tf_static is one message
of every transform with transient-local QoS.
"""

from __future__ import annotations

import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from unloc_stream.errors import InputError, OutputError
from unloc_stream.mcap.ros2_types import (
    TF_STATIC,
    TYPESTORE,
    Ros2Converter,
    base_frame_of,
    plan_topics,
    ros2_topic,
)

BAG_VERSION = 9
_INFINITE = (9223372036, 854775807)  # ROS 2's "infinite" QoS duration, as `ros2 bag record` writes it


@dataclass
class ExportStats:
    """What went into the bag, per ROS 2 topic, and what was left out."""

    messages: int = 0
    per_topic: dict[str, tuple[str, int]] = field(default_factory=dict)
    renamed: dict[str, str] = field(default_factory=dict)
    left_out: dict[str, str] = field(default_factory=dict)


def _qos(transient_local: bool) -> Any:
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    inf = QosTime(*_INFINITE)
    return Qos(
        QosHistory.KEEP_LAST,
        1 if transient_local else 10,
        QosReliability.RELIABLE,
        QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
        inf,
        inf,
        QosLiveliness.AUTOMATIC,
        inf,
        False,
    )


def export_ros2(src: Path, out: Path, force: bool = False, progress: bool = True) -> ExportStats:
    """Write the rosbag2 folder `out` from MCAP file `src`; nothing is left at `out` on an error."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from unloc_stream.mcap.reader import McapReader
    from unloc_stream.progress import Progress

    out = Path(out)
    if out.exists() or out.is_symlink():
        if not force:
            raise OutputError(f"{out}: exists (give --force to replace it)")
        if not out.is_dir() or not (out / "metadata.yaml").is_file():
            raise OutputError(f"{out}: exists and is no rosbag2 folder; not replaced")
    staging = out.parent / f".{out.name}.partial"
    if staging.exists():
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    typestore = get_typestore(getattr(Stores, TYPESTORE))
    stats = ExportStats()
    try:
        with McapReader(src) as reader:
            table = reader.topics()
            plan, stats.left_out = plan_topics(table)
            if not plan:
                raise InputError(f"{src}: no topic has a ROS 2 type (left out: {', '.join(stats.left_out)})")
            conv = Ros2Converter(typestore, base_frame_of(reader))
            names = {t: ros2_topic(t) for t in plan}
            stats.renamed = {t: n for t, n in names.items() if n != t}
            if len(set(names.values())) != len(names):
                raise InputError(f"{src}: two topics have one ROS 2 name: {sorted(names.items())}")
            total = sum(table[t].count or 0 for t in plan)
            bar = Progress(f"export {out.name}", total=total or None, unit="msgs", enabled=progress)
            writer = Writer(staging / out.name, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP)
            writer.set_custom_data("unloc.source", src.name)
            with writer:
                conns = {
                    t: writer.add_connection(
                        names[t], plan[t], typestore=typestore, offered_qos_profiles=[_qos(t == TF_STATIC)]
                    )
                    for t in plan
                }
                static: list[Any] = []
                static_time: int | None = None
                for msg in reader.messages(topics=list(plan)):
                    where = f"{src}: {msg.topic} at log time {msg.log_time_ns}"
                    info = table[msg.topic]
                    if msg.topic == TF_STATIC and info.schema_name == "foxglove.FrameTransform":
                        static.append(conv.transform(conv.parse(info.schema_name, msg.data, where)))
                        static_time = msg.log_time_ns if static_time is None else static_time
                        bar.update(1)  # one latched message with every transform, at the end
                        continue
                    ros = conv.convert(info.schema_name, info.message_encoding, plan[msg.topic], msg.data,
                                       where)
                    writer.write(
                        conns[msg.topic], msg.log_time_ns, typestore.serialize_cdr(ros, plan[msg.topic])
                    )
                    _count(stats, names[msg.topic], plan[msg.topic])
                    bar.update(1, len(msg.data))
                if static:
                    writer.write(
                        conns[TF_STATIC],
                        int(static_time or 0),
                        typestore.serialize_cdr(conv.tf_message(static), plan[TF_STATIC]),
                    )
                    _count(stats, names[TF_STATIC], plan[TF_STATIC])
            bar.close()
        if out.exists():
            shutil.rmtree(out)
        (staging / out.name).rename(out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return stats


def _count(stats: ExportStats, topic: str, msgtype: str) -> None:
    stats.messages += 1
    stats.per_topic[topic] = (msgtype, stats.per_topic.get(topic, (msgtype, 0))[1] + 1)


def print_summary(stats: ExportStats, out: Path, stream: Any = None) -> None:
    """What the bag holds, per topic, and what was renamed or left out."""
    stream = stream or sys.stdout
    print(f"export: {out}: {stats.messages} messages on {len(stats.per_topic)} topics", file=stream)
    for topic, (msgtype, n) in sorted(stats.per_topic.items()):
        print(f"  {topic:34s} {msgtype:45s} {n:7d}", file=stream)
    for topic, name in sorted(stats.renamed.items()):
        print(f"  renamed {topic} -> {name}", file=stream)
    for topic, why in sorted(stats.left_out.items()):
        print(f"  left out {topic}: {why}", file=stream)
