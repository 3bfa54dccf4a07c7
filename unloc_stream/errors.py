"""The project's errors: one base type and a subclass per kind of failure, so that a caller tells them apart
by type, not by message text. The command line turns each into one line on stderr and the exit code
`unloc_stream.cli.main.EXIT_CODES` gives it."""

from __future__ import annotations


class UnlocError(Exception):
    """Bad input or a failed operation; the message names the file and the place (line, row, byte)."""


class ConfigError(UnlocError):
    """A setting out of its range, or settings that contradict each other (an option, a config file)."""


class InputError(UnlocError):
    """An input that is missing or cannot be read: no such file, not a regular file, no permission."""


class FormatError(InputError):
    """An input whose content breaks its format: an MCAP record, a PNG, a CSV row, a checkpoint."""


class OutputError(UnlocError):
    """An output that cannot be written: it exists, its folder is missing, the disk is full."""


class NetworkError(UnlocError):
    """The network: a Zenoh session that cannot open, a peer that does not answer, a bad payload; a
    torchrun process group that cannot be joined."""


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
