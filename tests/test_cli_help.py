"""Every command's --help: examples, and a default shown only where it tells the reader something."""

from __future__ import annotations

import re

import pytest

from unloc_stream.cli.main import COMMANDS, main


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_help_has_examples_and_only_telling_defaults(command: str, capsys: pytest.CaptureFixture[str]
                                                     ) -> None:
    with pytest.raises(SystemExit) as done:
        main([command, "--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    assert "examples:" in text and f"unloc {command}" in text.split("examples:", 1)[1]
    flat = " ".join(text.split())
    for idle in ("(default: None)", "(default: False)", "(default: True)", "(default: [])", "(default: )"):
        assert idle not in flat, f"unloc {command} --help shows {idle}"
    # One default per option: a help that states its default in words gets no second one.
    options = re.split(r" (?=--?[a-z])", flat.split("options:", 1)[1])
    assert not [o for o in options if o.count("default") > 1], command


def test_record_help_shows_the_compression_default(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["record", "--help"])
    flat = " ".join(capsys.readouterr().out.split())
    assert "chunk compression of the recording (default: zstd)" in flat
    assert "--zstd-level N zstd's level (default 1:" in flat
