"""The project's JSON Schemas (schemas/*.json): load them by message name; validate messages against them."""

from __future__ import annotations

import copy
import json
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

from unloc_stream.errors import FormatError

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
TOPICS_FILE = "topics.json"


@cache
def schema_dir() -> Path:
    """`<repo>/schemas` in a checkout (editable install); else the copy shipped as package data."""
    repo = Path(__file__).resolve().parents[2] / "schemas"
    if (repo / TOPICS_FILE).is_file():
        return repo
    packaged = Path(str(resources.files("unloc_stream") / "data" / "schemas"))
    if (packaged / TOPICS_FILE).is_file():
        return packaged
    raise FormatError(f"schemas not found: neither {repo} nor {packaged} holds {TOPICS_FILE}")


def names() -> list[str]:
    """Names of every message schema (`unloc.Sample`, `unloc.PoseEstimate`, ...), sorted."""
    return sorted(p.stem for p in schema_dir().glob("unloc.*.json"))


@cache
def schema_bytes(name: str) -> bytes:
    """The schema file's bytes, exactly as an MCAP writer registers them."""
    path = schema_dir() / f"{name}.json"
    if not path.is_file():
        raise FormatError(f"no JSON schema named {name!r} in {schema_dir()} (known: {', '.join(names())})")
    return path.read_bytes()


@cache
def load(name: str) -> dict[str, Any]:
    """The parsed schema of message `name`."""
    try:
        return json.loads(schema_bytes(name))
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{schema_dir() / (name + '.json')}: line {exc.lineno}: invalid JSON: {exc.msg}"
        ) from None


@cache
def _validator(name: str) -> Any:
    from jsonschema import Draft202012Validator

    schema = load(name)
    Draft202012Validator.check_schema(schema)
    return Draft202012Validator(schema)


@cache
def _fast_check(name: str) -> Any:
    """The schema compiled to Python by fastjsonschema: ~30x quicker than walking it, for every message."""
    import fastjsonschema

    return fastjsonschema.compile(copy.deepcopy(load(name)))  # it rewrites the $refs of what it gets


def is_known(name: str) -> bool:
    """True when `name` has a schema file."""
    return (schema_dir() / f"{name}.json").is_file()


def validate(name: str, obj: Any) -> None:
    """Raise UnlocError naming the message and the JSON path of the first way `obj` breaks schema `name`.

    The compiled check passes good messages quickly; jsonschema, the reference, explains a bad one.
    """
    from fastjsonschema import JsonSchemaValueException

    try:
        _fast_check(name)(obj)
        return
    except JsonSchemaValueException as exc:
        fast_error = exc
    from jsonschema.exceptions import best_match  # only to explain a bad message

    error = best_match(_validator(name).iter_errors(obj))
    if error is not None:
        raise FormatError(f"{name}: invalid message at {error.json_path}: {error.message}")
    raise FormatError(f"{name}: invalid message at {fast_error.name}: {fast_error.message}")


@cache
def topic_table() -> dict[str, Any]:
    """The parsed schemas/topics.json: key rule, queryables and the list of topics."""
    path = schema_dir() / TOPICS_FILE
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FormatError(f"{path}: line {exc.lineno}: invalid JSON: {exc.msg}") from None
