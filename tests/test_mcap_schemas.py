"""The JSON Schemas in schemas/ and the topic table: valid draft 2020-12; good messages pass, bad fail."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
from jsonschema import Draft202012Validator

from unloc_core.sensors import Modality
from unloc_stream import topics
from unloc_stream.errors import UnlocError
from unloc_stream.mcap import schemas
from unloc_stream.mcap.schemas import validate
from unloc_stream.mcap.writer import McapWriter
from unloc_stream.rig import default_sensors

ARCH_SAMPLE = {
    "index": 17,
    "timestamp_ns": 1547131046353776000,
    "anchor": "radar",
    "frame_id": "world",
    "pose": {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
    "source": "ins",
    "frames": {
        "radar": {"topic": "/radar", "timestamp_ns": 1547131046353776000, "distance_m": 0.0},
        "velodyne_left": {"topic": "/velodyne_left", "timestamp_ns": 1547131046360000000, "distance_m": 0.12},
    },
}
ARCH_ESTIMATE = {
    "timestamp_ns": 1547131046353776000,
    "frame_id": "world",
    "pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
    "combination": "L1+C1+R",
    "sensors": [{"sensor": "velodyne_left", "timestamp_ns": 1547131046360000000}],
    "model_id": "sha256:ab12",
    "latency_ms": 12.5,
    "sample_index": 17,
}
STATUS = {
    "name": "w1",
    "model_id": "sha256:ab12",
    "timestamp_ns": 5,
    "uptime_s": 1.0,
    "sensors_selected": ["radar"],
    "sensors_alive": [],
    "sensors": {
        "radar": {
            "frames_in": 0,
            "frames_used": 0,
            "dropped_stale": 0,
            "bad_payloads": 0,
            "alive": False,
        }
    },
    "estimates_published": 0,
    "predictions_skipped": 0,
    "latency_ms": {"count": 0},
    "state": "idle_no_sensors",
    "message": "no sensor alive",
}


def test_every_schema_is_valid_draft_2020_12_and_named_after_its_file() -> None:
    assert schemas.names() == [
        "unloc.PoseEstimate",
        "unloc.Sample",
        "unloc.SensorsReply",
        "unloc.SensorsRequest",
        "unloc.StatusRequest",
        "unloc.WorkerStatus",
    ]
    for name in schemas.names():
        schema = schemas.load(name)
        Draft202012Validator.check_schema(schema)
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert schema["title"] == name
        assert json.loads(schemas.schema_bytes(name)) == schema


def test_documented_messages_validate_and_optional_fields_are_optional() -> None:
    validate("unloc.Sample", ARCH_SAMPLE)
    validate("unloc.PoseEstimate", ARCH_ESTIMATE)
    validate("unloc.WorkerStatus", STATUS)
    no_index = {k: v for k, v in ARCH_ESTIMATE.items() if k != "sample_index"}
    validate("unloc.PoseEstimate", no_index)
    no_distance = copy.deepcopy(ARCH_SAMPLE)
    del no_distance["frames"]["radar"]["distance_m"]
    validate("unloc.Sample", no_distance)
    for request in ({"op": "get"}, {"op": "set", "sensors": ["L1", "radar"]}):
        validate("unloc.SensorsRequest", request)
    validate("unloc.SensorsReply", {"ok": True, "sensors": ["radar"]})
    validate(
        "unloc.SensorsReply",
        {"ok": False, "sensors": ["radar"], "error": "unknown sensor", "unknown": ["L9"]},
    )
    validate("unloc.StatusRequest", {"op": "status"})


@pytest.mark.parametrize(
    ("name", "mutate", "where"),
    [
        ("unloc.Sample", lambda m: m["pose"]["orientation"].update(w="one"), r"\$\.pose\.orientation\.w"),
        ("unloc.Sample", lambda m: m.update(source="gps"), r"\$\.source"),
        ("unloc.Sample", lambda m: m["frames"]["radar"].pop("topic"), r"\$\.frames\.radar"),
        ("unloc.PoseEstimate", lambda m: m.update(latency_ms=-1), r"\$\.latency_ms"),
        ("unloc.PoseEstimate", lambda m: m.update(extra=1), r"\$"),
        (
            "unloc.PoseEstimate",
            lambda m: m["sensors"][0].update(timestamp_ns=1.5),
            r"\$\.sensors\[0\]\.timestamp_ns",
        ),
        ("unloc.WorkerStatus", lambda m: m.update(state="sleepy"), r"\$\.state"),
        ("unloc.WorkerStatus", lambda m: m["sensors"]["radar"].pop("alive"), r"\$\.sensors\.radar"),
    ],
)
def test_bad_messages_are_rejected_naming_message_and_path(name: str, mutate, where: str) -> None:
    good = {"unloc.Sample": ARCH_SAMPLE, "unloc.PoseEstimate": ARCH_ESTIMATE, "unloc.WorkerStatus": STATUS}[
        name
    ]
    bad = copy.deepcopy(good)
    mutate(bad)
    with pytest.raises(UnlocError, match=rf"^{name}: invalid message at {where}"):
        validate(name, bad)


def test_bad_control_messages_are_rejected() -> None:
    for request in ({"op": "set"}, {"op": "drop"}, {"op": "get", "sensors": []}):
        with pytest.raises(UnlocError, match=r"unloc\.SensorsRequest"):
            validate("unloc.SensorsRequest", request)
    with pytest.raises(UnlocError, match=r"unloc\.SensorsReply: invalid message at \$"):
        validate("unloc.SensorsReply", {"ok": False, "sensors": []})  # a failure needs its error text
    with pytest.raises(UnlocError, match=r"unloc\.StatusRequest"):
        validate("unloc.StatusRequest", {"op": "stats"})
    with pytest.raises(UnlocError, match=r"no JSON schema named 'unloc\.Nope'"):
        validate("unloc.Nope", {})


def test_writer_validates_json_messages_and_leaves_nothing_on_a_bad_one(tmp_path: Path) -> None:
    bad = copy.deepcopy(ARCH_SAMPLE)
    bad["index"] = -1
    path = tmp_path / "s.mcap"
    with pytest.raises(UnlocError, match=r"unloc.Sample: invalid message at \$\.index"):  # noqa: SIM117
        with McapWriter(path) as w:
            w.write("/unloc/samples", "unloc.Sample", ARCH_SAMPLE, ARCH_SAMPLE["timestamp_ns"])
            w.write("/unloc/samples", "unloc.Sample", bad, ARCH_SAMPLE["timestamp_ns"] + 1)
    assert list(tmp_path.iterdir()) == []


def test_topic_table_matches_topics_module() -> None:
    table = schemas.topic_table()
    rule = table["key_rule"]
    assert rule["default_prefix"] == topics.DEFAULT_PREFIX
    ex = rule["example"]
    assert topics.topic_to_key(ex["topic"], ex["prefix"]) == ex["key"]
    assert topics.key_to_topic(ex["key"], ex["prefix"]) == ex["topic"]
    rows = {t["topic"]: t for t in table["topics"]}
    assert len(rows) == len(table["topics"])
    for row in rows.values():
        assert set(row) == {"topic", "schema", "encoding", "rate_hz", "meaning"}
        assert row["encoding"] == ("json" if row["schema"].startswith("unloc.") else "protobuf")
        assert row["rate_hz"] is None or row["rate_hz"] > 0
        if row["schema"].startswith("unloc."):
            assert row["schema"] in schemas.names()
    expected_schema = {
        Modality.LIDAR: "foxglove.PointCloud",
        Modality.CAMERA: "foxglove.RawImage",
        Modality.RADAR: "foxglove.CompressedImage",
    }
    for sensor, modality in default_sensors().modalities:
        assert rows[topics.sensor_topic(sensor)]["schema"] == expected_schema[modality]
    fixed = {
        topics.TF_STATIC: "foxglove.FrameTransform",
        topics.SAMPLES: "unloc.Sample",
        topics.INS_POSE: "foxglove.PoseInFrame",
        topics.INS_FIX: "foxglove.LocationFix",
        topics.GPS_FIX: "foxglove.LocationFix",
        topics.VO: "foxglove.PoseInFrame",
        topics.RADAR_ODOMETRY: "foxglove.PoseInFrame",
        topics.RADAR_CARTESIAN: "foxglove.CompressedImage",
        topics.ground_truth_topic("<sensor>"): "foxglove.PoseInFrame",
        topics.estimate_topic("<combination>"): "unloc.PoseEstimate",
        topics.estimate_pose_topic("<combination>"): "foxglove.PoseInFrame",
        topics.worker_status_topic("<name>"): "unloc.WorkerStatus",
    }
    for topic, schema in fixed.items():
        assert rows[topic]["schema"] == schema, topic
    queryables = {q["key"]: q for q in table["queryables"]}
    assert queryables["<prefix>/worker/<name>/sensors"]["request"] == "unloc.SensorsRequest"
    assert queryables["<prefix>/worker/<name>/sensors"]["reply"] == "unloc.SensorsReply"
    assert queryables["<prefix>/worker/<name>/status"]["reply"] == "unloc.WorkerStatus"
