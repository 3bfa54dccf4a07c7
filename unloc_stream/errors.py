"""The one error type the CLI turns into a single line on stderr and exit code 2."""

from __future__ import annotations


class UnlocError(Exception):
    """Bad input or a failed operation; the message names the file and the place (line, row, byte)."""

    exit_code = 2
