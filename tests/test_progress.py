"""The progress line: rate, ETA, and in a log (not a terminal) each state printed once."""

from __future__ import annotations

import io

from unloc_stream.progress import Progress, format_seconds


def test_a_log_gets_each_state_once_and_the_final_one_when_it_is_new() -> None:
    log = io.StringIO()
    bar = Progress("convert x", total=4, stream=log, interval_s=0.0)
    for _ in range(4):
        bar.update(1, 1_000_000)
    bar.close()  # the last update already printed 4/4: closing adds nothing
    lines = log.getvalue().splitlines()
    assert [ln.split(" | ")[1] for ln in lines] == [f"{k}/4 frames ({25.0 * k:5.1f}%)" for k in (1, 2, 3, 4)]
    assert "ETA" in lines[0] and "elapsed" in lines[-1] and "MB/s" in lines[0]
    later = io.StringIO()
    bar = Progress("record y", stream=later, interval_s=0.0, unit="msgs")
    bar.update(1)  # drawn
    bar.interval_s = 3600.0
    bar.update(2)  # not yet: within the interval
    bar.close()  # so the final state (3 msgs) is new and printed
    assert [ln.split(" | ")[1] for ln in later.getvalue().splitlines()] == ["1 msgs", "3 msgs"]


def test_format_seconds() -> None:
    assert [format_seconds(s) for s in (12.3, 754, 7300)] == ["12s", "12m34s", "2h01m"]


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_line_printed_above_a_terminal_progress_line_clears_it_and_draws_it_again() -> None:
    term = _Terminal()
    bar = Progress("convert z", total=10, stream=term, interval_s=0.0)
    bar.update(3)
    bar.print_above("unloc convert: warning: w")
    bar.update(1)
    clear = "\r\x1b[2K"
    shown = term.getvalue().split(clear)
    assert shown[0] == ""
    assert shown[1].startswith("convert z | 3/10 frames") and "\n" not in shown[1]
    assert shown[2] == "unloc convert: warning: w\n"  # on a line of its own, not after the progress text
    assert shown[3].startswith("convert z | 3/10 frames")  # drawn again below the warning
    assert shown[4].startswith("convert z | 4/10 frames")
    log = io.StringIO()
    quiet = Progress("convert q", total=10, stream=log, interval_s=0.0)
    quiet.update(1)
    quiet.print_above("w")  # a log: just the line, between the progress lines
    assert log.getvalue().splitlines()[1] == "w"
