"""The human-readable summaries that replay, record, localize and pipeline print when they stop.

Each is printed before the command's one JSON line (`{"record": {...}}`, the same as `--summary-json`
writes), so that a user reads the figures and a script still parses the last line.
"""

from __future__ import annotations

from typing import Any


def _ms(value: float | None) -> str:
    return f"{value:.1f} ms" if value is not None else "-"


def _mb(nbytes: int) -> str:
    return f"{nbytes / 1e6:.1f} MB"


def replay_text(summary: dict[str, Any], file: str) -> str:
    """`unloc replay`: what was sent, in how long, and how late the pace ran at worst."""
    per = summary["per_topic"]
    parts = [f"replay {file}: {summary['messages']} messages ({_mb(summary['bytes'])}) on {len(per)} "
             f"topic{'s' if len(per) != 1 else ''} in {summary['wall_s']:.1f} s"]
    if summary.get("passes", 1) > 1:
        parts.append(f"{summary['passes']} passes")
    parts.append(f"at most {_ms(summary.get('max_late_ms'))} behind the recorded pace")
    if summary.get("preloaded_bytes"):
        parts.append(f"{_mb(summary['preloaded_bytes'])} preloaded")
    return "; ".join(parts)


def record_text(summary: dict[str, Any], out: str) -> str:
    """`unloc record`: what was written, how far behind the sender, and what was left out and why."""
    per = summary["per_topic"]
    lat = summary.get("latency_ms") or {}
    lines = [f"record {out}: {summary['messages']} messages ({_mb(summary['bytes'])}) on {len(per)} "
             f"topic{'s' if len(per) != 1 else ''}; publish -> write p50 {_ms(lat.get('p50'))}, "
             f"p99 {_ms(lat.get('p99'))}; at most {summary.get('max_waiting', 0)} waiting to be written; "
             f"written at {summary.get('writer', 'normal priority')}"]
    left = [f"{summary[key]} {why}" for key, why in (
        ("bad_attachments", "with an attachment that did not read"),
        ("no_schema", "whose schema no publisher announced"),
        ("schema_mismatch", "sent with another schema than their topic's"),
        ("too_many_topics", "on topics past the recording's limit"),
        ("rejected", "that the MCAP writer refused")) if summary.get(key)]
    if left:
        lines.append("  not written: " + ", ".join(left) + " (the first of each kind is above)")
    lost = summary.get("lost") or {}
    gaps = summary.get("gaps") or {}
    if lost:
        lines.append("  lost on the way (gaps in the publishers' counts): " + ", ".join(
            f"{t} {n} in {gaps.get(t, 1)} gap{'s' if gaps.get(t, 1) != 1 else ''}" for t, n in lost.items())
            + " (also in the file's unloc.record.loss metadata)")
    dropped = summary.get("dropped_queue_full") or {}
    if dropped:
        lines.append("  dropped, the queue held its limit of bytes (--max-queue-mb): "
                     + ", ".join(f"{t} {n}" for t, n in dropped.items()))
    if summary.get("before_first"):
        lines.append("  sent before the recording started: " + ", ".join(
            f"{t} {n}" for t, n in summary["before_first"].items()))
    for line in (summary.get("schemas_refused") or [])[:3]:
        lines.append(f"  {line}")
    return "\n".join(lines)


def _estimates(status: dict[str, Any]) -> str:
    lat = status.get("latency_ms") or {}
    return (f"{status['estimates_published']} estimates (pacing frames skipped "
            f"{status['predictions_skipped']}); frame -> estimate p50 {_ms(lat.get('p50'))}, "
            f"p95 {_ms(lat.get('p95'))}; selected {', '.join(status['sensors_selected']) or 'none'}")


def _sensor_lines(status: dict[str, Any], alive: bool) -> list[str]:
    lines = []
    for sensor, st in status["sensors"].items():
        state = ("alive  " if st.get("alive") else "gone  ") if alive else ""
        lines.append(f"  {sensor:15s} {state}frames in {st['frames_in']:6d} used {st['frames_used']:6d} "
                     f"stale {st['dropped_stale']:4d} bad {st['bad_payloads']:4d}")
    return lines


def worker_text(status: dict[str, Any]) -> str:
    """`unloc localize`: estimates, latency, and per sensor the frames that came, were used or refused."""
    lines = [f"localize {status['name']}: {_estimates(status)}", *_sensor_lines(status, alive=False)]
    if status["estimates_published"] == 0:
        lines.append(f"  no pose was published: {status['message']}")
    return "\n".join(lines)


def status_text(status: dict[str, Any]) -> str:
    """`unloc sensors --status`: a running worker's state, estimates and sensors, alive or gone."""
    return "\n".join([
        f"worker {status['name']} (model {status['model_id']}, up {status['uptime_s']:.0f} s): "
        f"{status['state']}: {status['message']}",
        f"  {_estimates(status)}",
        *_sensor_lines(status, alive=True),
        *([f"  fusion: {status['fusion']}"] if status.get("fusion") else []),
    ])


def pipeline_text(summary: dict[str, Any]) -> str:
    """`unloc pipeline`: frames, poses, drops and latency of the three processes."""
    lat = summary.get("latency_ms") or {}
    lines = [
        f"pipeline {summary['file']} -> {summary['output']} in {summary['wall_s']:.1f} s",
        f"  replayed {summary['frames_replayed']} messages; recorded {summary['recorded']}",
        f"  poses {summary['poses']} (recorded {summary['recorded_estimates']}), "
        f"pacing frames skipped {summary['predictions_skipped']}",
        f"  latency p50 {_ms(lat.get('p50'))}, p95 {_ms(lat.get('p95'))}",
    ]
    for sensor, st in summary["sensors"].items():
        lines.append(f"  {sensor:15s} sent {st['sent']:6d} received {st['received']:6d} "
                     f"skipped {st['skipped']:4d} before first {st.get('before_first', 0):3d} "
                     f"lost {st['lost']:4d} used {st['used']:6d} "
                     f"stale {st['stale']:4d} bad {st['bad']:4d}")
    short = summary.get("recorded_short") or {}
    if short:
        lines.append("  not in the recording: " + ", ".join(f"{t} {n}" for t, n in sorted(short.items()))
                     + " of the replayed messages (the recorder's line on stderr says why)")
    lines.append("  exit codes " + ", ".join(f"{k} {v}" for k, v in summary["exit_codes"].items()))
    if summary["poses"] == 0:
        why = ("with --fast the replay can end before the worker's first prediction; replay at --rate 1"
               if summary.get("fast") else "no pacing-sensor frame arrived fresh while the worker ran")
        lines.append(f"  no pose was published: {why}")
    return "\n".join(lines)
