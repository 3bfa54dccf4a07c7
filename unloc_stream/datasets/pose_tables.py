"""Pose tables shared by the datasets: TUM, KITTI and CSV rows (the pcd folder, KITTI, Apollo), read with
every row checked (numbers, times in range and increasing, rotations), a bad row named by file and line.
"""

from __future__ import annotations

from collections.abc import Callable
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import TypeVar

import numpy as np

from unloc_stream.datasets.base import (
    TIMES_TEXT,
    check_table_numbers,
    present,
    reject,
    time_in_range,
    zero_quaternion,
)
from unloc_stream.datasets.decoding import read_bytes
from unloc_stream.errors import ConfigError, FormatError, UnlocError

T = TypeVar("T")

UNITS_NS = {"s": 10**9, "ms": 10**6, "us": 10**3, "ns": 1}
TUM_NAMES = ("x", "y", "z", "qx", "qy", "qz", "qw")
"""The numbers of a TUM row after its time (also those of an Apollo row after its id and time)."""
ROTATION_TOLERANCE = 1e-2
"""How far a KITTI pose row's R·Rᵀ may be off the identity (KITTI's own are within about 1e-6, text with four
decimals within 1e-4); a row beyond it is no rotation. Within it the nearest rotation is taken."""

KITTI_NAMES = ("r00", "r01", "r02", "tx", "r10", "r11", "r12", "ty", "r20", "r21", "r22", "tz")
"""The 12 numbers of a KITTI pose row: the 3×4 [R|t], row by row."""




def seconds_to_ns(text: str, unit: str = "s") -> int:
    """A decimal time string in `unit` as exact integer nanoseconds (no float rounding at 1e9 s);
    InvalidOperation for text that is not a finite decimal number (`nan`, `inf` too)."""
    value = Decimal(text)
    if not value.is_finite():
        raise InvalidOperation(f"{text!r} is not a finite number")
    return int((value * UNITS_NS[unit]).to_integral_value())


def check_row_time(path: Path, lineno: int, t_ns: int) -> int:
    """`t_ns`, or UnlocError naming the file and line when it lies outside the times a conversion can
    write (checked per row, before the order, so that it is this row that is named or skipped)."""
    if not time_in_range(t_ns):
        shown = str(t_ns) if abs(t_ns) < 10**30 else f"{Decimal(t_ns):.3e}"  # `1e400` has 400 digits
        raise FormatError(f"{path}: line {lineno}: time {shown} ns is outside {TIMES_TEXT}")
    return t_ns


def _numbers(path: Path, lineno: int, fields: list[str], n: int) -> list[float]:
    if len(fields) != n:
        raise FormatError(f"{path}: line {lineno}: {len(fields)} values, expected {n}")
    try:
        return [float(v) for v in fields]
    except ValueError:
        raise FormatError(f"{path}: line {lineno}: not a number in {' '.join(fields)!r}") from None


def data_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) of a pose table's lines that are neither blank nor `#` comments."""
    if not present(path):
        raise FormatError(f"{path}: pose file not found")
    return [
        (i, ln.strip())
        for i, ln in enumerate(read_bytes(path).decode("utf-8", errors="replace").splitlines(), start=1)
        if ln.strip() and not ln.lstrip().startswith("#")
    ]


def parsed_rows(path: Path, rows: list[tuple[int, str]], parse: Callable[[int, str], T], skip_bad: bool,
                skipped: list[str] | None) -> list[tuple[int, T]]:
    """(line number, parse(line number, text)) of each row; with `skip_bad` a row whose parse raises
    UnlocError is left out and named in `skipped`."""
    out = []
    for lineno, line in rows:
        try:
            out.append((lineno, parse(lineno, line)))
        except UnlocError as exc:
            reject(str(exc), skip_bad, [] if skipped is None else skipped)
    return out


def increasing_rows(path: Path, rows: list[tuple[int, str]], parse: Callable[[int, str], T],
                    time_of: Callable[[T], int], skip_bad: bool, skipped: list[str] | None
                    ) -> list[tuple[int, T]]:
    """`parsed_rows` whose time (`time_of` the parsed value, ns) strictly increases; a row going backwards
    is an error naming its line, or with `skip_bad` left out and named in `skipped`."""
    out: list[tuple[int, T]] = []
    for lineno, value in parsed_rows(path, rows, parse, skip_bad, skipped):
        t = time_of(value)
        if out and t <= (last := time_of(out[-1][1])):
            reject(f"{path}: line {lineno}: time goes backwards ({t} ns after {last})", skip_bad,
                   [] if skipped is None else skipped)
            continue
        out.append((lineno, value))
    return out


def row_ordinals(path: Path, lines: list[int], header: int = 0) -> list[int]:
    """The position of each of `lines` among the file's data rows (after `header` rows): the frame a
    table that is paired by order gives that row to."""
    position = {lineno: k - header for k, (lineno, _) in enumerate(data_lines(path))}
    return [position[ln] for ln in lines]


def _row_pose(path: Path, lineno: int, position: list[float], quat_xyzw: list[float]) -> np.ndarray:
    """T_world_sensor of one pose row; a zero quaternion is an error that names the row."""
    from unloc_core import geometry

    try:  # the numbers are finite (check_table_numbers), so only a zero norm is left to refuse
        return geometry.pose_to_matrix(position, quat_xyzw)
    except ValueError:
        raise zero_quaternion(f"{path}: line {lineno}", quat_xyzw) from None


def read_tum(path: Path, skip_bad: bool = False, skipped: list[str] | None = None
             ) -> tuple[list[int], np.ndarray, list[int]]:
    """TUM rows `t x y z qx qy qz qw` (t in seconds) → times ns, (N, 4, 4) poses, line numbers."""

    def parse(lineno: int, line: str) -> tuple[int, np.ndarray]:
        fields = line.split()
        v = _numbers(path, lineno, fields, 8)
        check_table_numbers(f"{path}: line {lineno}", TUM_NAMES, fields[1:], v[1:])
        try:
            t = seconds_to_ns(fields[0])
        except InvalidOperation:
            raise FormatError(f"{path}: line {lineno}: bad time {fields[0]!r}") from None
        return check_row_time(path, lineno, t), _row_pose(path, lineno, v[1:4], v[4:8])

    rows = increasing_rows(path, data_lines(path), parse, lambda v: v[0], skip_bad, skipped)
    return ([t for _, (t, _) in rows], np.array([m for _, (_, m) in rows]).reshape(-1, 4, 4),
            [n for n, _ in rows])


def read_kitti_poses(path: Path, skip_bad: bool = False, skipped: list[str] | None = None
                     ) -> tuple[np.ndarray, list[int]]:
    """KITTI rows of 12 values (row-major 3×4 [R|t]) → (N, 4, 4) poses, line numbers."""

    def parse(lineno: int, line: str) -> np.ndarray:
        fields = line.split()
        v = _numbers(path, lineno, fields, 12)
        check_table_numbers(f"{path}: line {lineno}", KITTI_NAMES, fields, v)
        m = np.eye(4)
        m[:3, :] = np.array(v).reshape(3, 4)
        rot = m[:3, :3]
        det = float(np.linalg.det(rot))
        off = float(np.abs(rot @ rot.T - np.eye(3)).max())
        if not det > 0 or off > ROTATION_TOLERANCE:
            why = f"determinant {det:.3g}" if not det > 0 else f"R·Rᵀ is off the identity by {off:.3g}"
            raise FormatError(f"{path}: line {lineno}: r00 … r22 is not a rotation ({why})")
        return m

    rows = parsed_rows(path, data_lines(path), parse, skip_bad, skipped)
    return np.array([m for _, m in rows]).reshape(-1, 4, 4), [n for n, _ in rows]


def read_csv_poses(path: Path, columns: list[str], unit: str, skip_bad: bool = False,
                   skipped: list[str] | None = None) -> tuple[list[int], np.ndarray, list[int]]:
    """A CSV with a header; `columns` names the t, x, y, z, qx, qy, qz, qw columns in that order."""

    if len(columns) != 8:
        raise ConfigError(f"--csv-columns: {len(columns)} name(s) ({','.join(columns)}), expected 8: the "
                         f"time, x, y, z, qx, qy, qz and qw columns of {path.name}'s header, in that order")
    rows = data_lines(path)
    if not rows:
        raise FormatError(f"{path}: empty pose file")
    header = [h.strip() for h in rows[0][1].split(",")]
    try:
        idx = [header.index(c) for c in columns]
    except ValueError:
        missing = [c for c in columns if c not in header]
        raise FormatError(
            f"{path}: line {rows[0][0]}: header lacks column(s) {', '.join(missing)} "
            f"(has {', '.join(header)})"
        ) from None

    def parse(lineno: int, line: str) -> tuple[int, np.ndarray]:
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != len(header):
            raise FormatError(f"{path}: line {lineno}: {len(fields)} columns, expected {len(header)}")
        picked = [fields[i] for i in idx]
        v = _numbers(path, lineno, picked, 8)
        check_table_numbers(f"{path}: line {lineno}", columns[1:], picked[1:], v[1:])
        try:
            t = seconds_to_ns(picked[0], unit)
        except InvalidOperation:
            raise FormatError(f"{path}: line {lineno}: bad time {picked[0]!r}") from None
        return check_row_time(path, lineno, t), _row_pose(path, lineno, v[1:4], v[4:8])

    parsed = increasing_rows(path, rows[1:], parse, lambda v: v[0], skip_bad, skipped)
    return ([t for _, (t, _) in parsed], np.array([m for _, (_, m) in parsed]).reshape(-1, 4, 4),
            [n for n, _ in parsed])
