"""The description of an MCAP file that `unloc info` prints: channels (schema, encoding, count, rate, first
and last time, bytes), totals, metadata and attachments, from `McapReader.scan`."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any


def iso_utc(ns: int | None) -> str:
    """1547131046353776000 -> '2019-01-10T14:37:26.353776000Z'."""
    if ns is None:
        return "-"
    seconds, frac = divmod(ns, 1_000_000_000)
    return datetime.fromtimestamp(seconds, UTC).strftime("%Y-%m-%dT%H:%M:%S") + f".{frac:09d}Z"


def human_bytes(n: int) -> str:
    """1234567 -> '1.2 MB'."""
    value = float(n)
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if value < 1000 or unit == "TB":
            return f"{int(value)} B" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1000
    return f"{n} B"


def report_dict(report: Any) -> dict[str, Any]:
    """The scan report as plain JSON-ready values."""
    duration = None
    if report.first_ns is not None and report.last_ns is not None:
        duration = (report.last_ns - report.first_ns) / 1e9
    return {
        "file": str(report.path),
        "size": report.size,
        "profile": report.profile,
        "library": report.library,
        "message_count": report.message_count,
        "chunks": report.chunks,
        "compression": report.compression,
        "first_ns": report.first_ns,
        "last_ns": report.last_ns,
        "first_utc": iso_utc(report.first_ns) if report.first_ns is not None else None,
        "last_utc": iso_utc(report.last_ns) if report.last_ns is not None else None,
        "duration_s": duration,
        "has_summary": report.has_summary,
        "channels": [
            {
                "topic": c.topic,
                "schema": c.schema_name,
                "schema_encoding": c.schema_encoding,
                "message_encoding": c.message_encoding,
                "count": c.count,
                "rate_hz": c.rate_hz,
                "first_ns": c.first_ns,
                "last_ns": c.last_ns,
                "first_utc": iso_utc(c.first_ns) if c.first_ns is not None else None,
                "last_utc": iso_utc(c.last_ns) if c.last_ns is not None else None,
                "bytes": c.bytes,
            }
            for c in report.channels
        ],
        "metadata": [{"name": m.name, "data": m.data, "offset": m.offset} for m in report.metadata],
        "attachments": [
            {
                "name": a.name,
                "media_type": a.media_type,
                "size": a.size,
                "log_time_ns": a.log_time_ns,
                "offset": a.offset,
            }
            for a in report.attachments
        ],
        "read_up_to": report.read_up_to,
        "damage": report.damage,
    }


def _table(rows: list[list[str]], right: set[int]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    out = []
    for row in rows:
        cells = [
            c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True))
        ]
        out.append("  ".join(cells).rstrip())
    return out


def _channel_lines(d: dict[str, Any]) -> list[str]:
    """The channel table of `report_dict` with its totals row (nothing for a file without channels)."""
    lines: list[str] = []
    if not d["channels"]:
        return lines
    rows = [
        [
            "topic",
            "schema",
            "encoding",
            "count",
            "rate Hz",
            "first (UTC)",
            "first ns",
            "last (UTC)",
            "last ns",
            "bytes",
        ]
    ]
    for c in d["channels"]:
        rows.append(
            [
                c["topic"],
                c["schema"] or "-",
                c["message_encoding"],
                str(c["count"]),
                f"{c['rate_hz']:.3f}" if c["rate_hz"] is not None else "-",
                iso_utc(c["first_ns"]),
                str(c["first_ns"]) if c["first_ns"] is not None else "-",
                iso_utc(c["last_ns"]),
                str(c["last_ns"]) if c["last_ns"] is not None else "-",
                str(c["bytes"]),
            ]
        )
    total = sum(c["bytes"] for c in d["channels"])
    rows.append(["total", "", "", str(d["message_count"]), "", "", "", "", "", str(total)])
    lines.append("")
    lines.extend(_table(rows, right={3, 4, 6, 8, 9}))
    return lines


def format_report(d: dict[str, Any]) -> str:
    """The human-readable text of `report_dict`."""
    lines = [f"file:        {d['file']}  ({human_bytes(d['size'])}, {d['size']} bytes)"]
    if d["library"] or d["profile"]:
        lines.append(f"library:     {d['library'] or '-'}    profile: {d['profile'] or '-'}")
    comp = ", ".join(f"{k} {v}" for k, v in sorted(d["compression"].items())) or "-"
    lines.append(f"messages:    {d['message_count']} in {d['chunks']} chunks ({comp})")
    lines.append(
        f"start:       {iso_utc(d['first_ns'])}  ({d['first_ns'] if d['first_ns'] is not None else '-'})"
    )
    lines.append(
        f"end:         {iso_utc(d['last_ns'])}  ({d['last_ns'] if d['last_ns'] is not None else '-'})"
    )
    if d["duration_s"] is not None:
        lines.append(f"duration:    {d['duration_s']:.3f} s")
    if d["damage"]:
        lines.append(
            f"summary:     {'present' if d['has_summary'] else 'missing'}; "
            f"readable up to byte {d['read_up_to']} of {d['size']}"
        )
    else:
        lines.append(
            f"summary:     {'present' if d['has_summary'] else 'none (file has no summary section)'}"
        )
    lines.extend(_channel_lines(d))
    lines.append("")
    lines.append(f"metadata ({len(d['metadata'])}):")
    for m in d["metadata"]:
        pairs = ", ".join(f"{k}={v}" for k, v in m["data"].items())
        lines.append(f"  {m['name']}: {pairs if len(pairs) <= 160 else pairs[:157] + '...'}")
    lines.append(f"attachments ({len(d['attachments'])}):")
    if d["attachments"]:
        rows = [["name", "media type", "size", "log time (UTC)"]]
        rows += [
            [a["name"], a["media_type"], str(a["size"]), iso_utc(a["log_time_ns"])] for a in d["attachments"]
        ]
        lines.extend("  " + line for line in _table(rows, right={2}))
    return "\n".join(lines)
