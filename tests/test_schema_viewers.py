"""The JSON schemas of the MCAP topics parse in a Lichtblick/Foxglove-style JSON-schema parser (which turns
a schema into message fields for its panels), and still validate what they validated."""

from __future__ import annotations

import copy
from typing import Any

import pytest

from unloc_stream.errors import UnlocError
from unloc_stream.mcap import schemas

MCAP_JSON_SCHEMAS = ("unloc.Sample", "unloc.PoseEstimate", "unloc.WorkerStatus")
PRIMITIVES = {"boolean": "bool", "string": "string", "number": "float64", "integer": "float64"}


def viewer_fields(schema: dict[str, Any], type_name: str, out: dict[str, list[tuple[str, str]]]) -> None:
    """The rules of the viewers' parser: every object has `type: object` and `properties`; every field one
    `type` string (no `$ref`, no type lists, no bare `enum`); arrays name their items' type; strings carry
    no content encoding other than base64."""
    if schema.get("type") != "object":
        raise ValueError(f"{type_name}: expected type object, got {schema.get('type')!r}")
    if not isinstance(schema.get("properties"), dict):
        raise ValueError(f"{type_name}: an object without properties")
    fields = []
    for name, field in schema["properties"].items():
        kind = field.get("type")
        kind = kind if isinstance(kind, str) else repr(kind)
        if "$ref" in field:
            raise ValueError(f"{type_name}.{name}: $ref")
        if kind in PRIMITIVES:
            if field.get("contentEncoding") not in (None, "base64"):
                raise ValueError(f"{type_name}.{name}: content encoding")
            fields.append((name, PRIMITIVES[kind]))
        elif kind == "object":
            viewer_fields(field, f"{type_name}.{name}", out)
            fields.append((name, f"{type_name}.{name}"))
        elif kind == "array":
            item = field.get("items", {}).get("type")
            if item == "object":
                viewer_fields(field["items"], f"{type_name}.{name}", out)
                fields.append((name, f"{type_name}.{name}[]"))
            elif item in PRIMITIVES:
                fields.append((name, PRIMITIVES[item] + "[]"))
            else:
                raise ValueError(f"{type_name}.{name}: array items of type {item!r}")
        else:
            raise ValueError(f"{type_name}.{name}: unsupported type {kind!r}")
    out[type_name] = fields


@pytest.mark.parametrize("name", MCAP_JSON_SCHEMAS)
def test_topic_schemas_parse_in_the_viewers_parser(name: str) -> None:
    types: dict[str, list[tuple[str, str]]] = {}
    viewer_fields(schemas.load(name), name, types)
    assert "$defs" not in schemas.load(name)
    assert ("timestamp_ns", "float64") in types[name]
    assert types[f"{name}.pose.position" if name != "unloc.WorkerStatus" else f"{name}.latency_ms"]


def test_the_rules_refuse_what_the_old_schemas_had() -> None:
    for bad in ({"type": "object", "properties": {"p": {"$ref": "#/$defs/pose"}}},
                {"type": "object", "properties": {"s": {"enum": ["a", "b"]}}},
                {"type": "object", "properties": {"m": {"type": "object", "additionalProperties": {}}}},
                {"type": "object", "properties": {"n": {"type": ["integer", "null"]}}}):
        with pytest.raises(ValueError):
            viewer_fields(bad, "t", {})


def test_sensor_keyed_maps_list_the_known_sensors_and_still_check_any_other() -> None:
    types: dict[str, list[tuple[str, str]]] = {}
    viewer_fields(schemas.load("unloc.Sample"), "s", types)
    assert ("timestamp_ns", "float64") in types["s.frames.radar"]
    sample = {"index": 0, "timestamp_ns": 5, "anchor": "radar", "frame_id": "map", "source": "ins",
              "pose": {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}},
              "frames": {"radar": {"topic": "/radar", "timestamp_ns": 5},
                         "thermal": {"topic": "/thermal", "timestamp_ns": 6}}}
    schemas.validate("unloc.Sample", sample)
    for sensor in ("radar", "thermal"):
        bad = copy.deepcopy(sample)
        bad["frames"][sensor]["timestamp_ns"] = -1
        with pytest.raises(UnlocError, match=rf"\$\.frames\.{sensor}"):
            schemas.validate("unloc.Sample", bad)


def test_status_before_the_first_frame_has_no_nulls_and_nulls_are_refused() -> None:
    status = {"name": "w", "model_id": "m", "timestamp_ns": 1, "uptime_s": 0.0, "sensors_selected": ["radar"],
              "sensors_alive": [], "estimates_published": 0, "predictions_skipped": 0, "state": "starting",
              "message": "", "latency_ms": {"count": 0},
              "sensors": {"radar": {"frames_in": 0, "frames_used": 0, "dropped_stale": 0, "bad_payloads": 0,
                                    "alive": False}}}
    schemas.validate("unloc.WorkerStatus", status)
    for path, value in ((("latency_ms", "p50"), None), (("sensors", "radar", "last_frame_ns"), None),
                        (("latency_ms", "p95"), -1.0)):
        bad = copy.deepcopy(status)
        node = bad
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        with pytest.raises(UnlocError, match=r"unloc\.WorkerStatus: invalid message"):
            schemas.validate("unloc.WorkerStatus", bad)
