"""The one error type the CLI turns into a single line on stderr and exit code 2."""

from __future__ import annotations


class UnlocError(Exception):
    """Bad input or a failed operation; the message names the file and the place (line, row, byte)."""

    exit_code = 2


def os_reason(exc: BaseException) -> str:
    """Why a write failed, in words: the OSError's text, also where a library wrapped it (torch.save
    raises RuntimeError("unexpected pos ...") with the OSError as its context)."""
    seen: BaseException | None = exc
    for _ in range(8):
        if seen is None:
            break
        if isinstance(seen, OSError) and seen.strerror:
            return seen.strerror
        seen = seen.__cause__ or seen.__context__
    text = str(exc).strip().splitlines()
    if text and "unexpected pos" in text[0]:  # torch's stream writer, writing to a path, says only this
        return "the write stopped short (the disk is full, or a file-size limit was reached)"
    return text[0] if text else type(exc).__name__
