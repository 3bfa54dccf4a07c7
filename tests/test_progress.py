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
