"""Conventions every command keeps: list options as comma lists, one quiet flag, one --device default,
and a top-level help that says what each command takes."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest
from live_helpers import write_drive

import unloc_stream.cli.info as cmd_info
from unloc_stream.cli.main import COMMANDS, DEVICE_HELP, build_parser, main
from unloc_stream.live.config import free_port

PROGRESS_COMMANDS = ("convert", "info", "train", "score", "replay", "record", "pipeline", "localize")
DEVICE_COMMANDS = ("localize", "train", "score")


def subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def option(parser: argparse.ArgumentParser, flag: str) -> argparse.Action | None:
    return next((a for a in parser._actions if flag in a.option_strings), None)


@pytest.mark.parametrize("argv, dest, want", [
    (["replay", "--topics", "/radar", "drive.mcap"], "topics", ["/radar"]),
    (["replay", "--topics", "/radar,/velodyne_left", "drive.mcap"], "topics", ["/radar", "/velodyne_left"]),
    (["replay", "--topics", "/radar", "--topics", "/gps/ins", "drive.mcap"], "topics",
     ["/radar", "/gps/ins"]),
    (["replay", "--wait-for", "unloc/car/worker/w,unloc/car/recorder/r", "drive.mcap"], "wait_for",
     ["unloc/car/worker/w", "unloc/car/recorder/r"]),
    (["record", "--topics", "/unloc/estimate/w,/unloc/pose/w", "out.mcap"], "topics",
     ["/unloc/estimate/w", "/unloc/pose/w"]),
    (["pipeline", "--topics", "/radar", "drive.mcap", "--model", "m.pt", "-o", "p.mcap"], "topics",
     ["/radar"]),
    (["score", "--baseline", "a.mcap,b.mcap", "drive.mcap", "--model", "m.pt"], "baseline",
     ["a.mcap", "b.mcap"]),
    (["train", "--val", "v1.mcap,v2.mcap", "drive.mcap", "-o", "m.pt"], "val", ["v1.mcap", "v2.mcap"]),
])
def test_list_options_take_one_comma_list_and_leave_the_positional(argv, dest, want) -> None:
    args = build_parser().parse_args(argv)
    assert getattr(args, dest) == want
    if argv[0] in ("train", "score"):
        assert args.files == [Path("drive.mcap")]
        return
    positional = "out" if argv[0] == "record" else "file"
    assert getattr(args, positional) == Path("out.mcap" if argv[0] == "record" else "drive.mcap")


def test_replay_with_topics_before_the_file_runs_on_that_file(tmp_path: Path, capsys) -> None:
    """`unloc replay --topics /radar FILE.mcap` reads FILE.mcap (it failed: FILE was taken as a topic)."""
    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=0.2, sensors=("velodyne_left",), extra_topics=False)
    rc = main(["replay", "--topics", "/nope,/velodyne_left", str(src), "--quiet",
               "--listen", f"tcp/127.0.0.1:{free_port()}"])
    err = capsys.readouterr().err
    assert rc == 2 and "drive.mcap" in err and "no channel '/nope'" in err, err
    assert len(err.strip().splitlines()) == 1


def test_an_empty_list_is_one_usage_line(capsys) -> None:
    with pytest.raises(SystemExit) as done:
        main(["replay", "--topics", ",", "drive.mcap"])
    assert done.value.code == 2
    assert "argument --topics: expected a comma-separated list, got ','" in capsys.readouterr().err


@pytest.mark.parametrize("command", PROGRESS_COMMANDS)
def test_every_command_that_prints_progress_has_one_quiet_flag(command: str) -> None:
    parser = subparsers()[command]
    quiet = option(parser, "--quiet")
    assert quiet is not None and quiet.option_strings == ["-q", "--quiet"] and quiet.dest == "quiet"
    assert quiet.help.startswith("no progress line") or quiet.help.startswith("no ready line")
    assert option(parser, "--no-progress") is None


def test_info_quiet_hides_the_progress_line(tmp_path: Path, monkeypatch, capsys) -> None:
    src = tmp_path / "drive.mcap"
    write_drive(src, seconds=0.2, sensors=("velodyne_left",), extra_topics=False)
    monkeypatch.setattr(cmd_info, "PROGRESS_MIN_BYTES", 0)
    assert main(["info", str(src)]) == 0
    assert "scanning" in capsys.readouterr().err
    assert main(["info", str(src), "-q"]) == 0
    assert capsys.readouterr().err == ""


def test_device_has_one_default_for_every_command_that_runs_the_network() -> None:
    parsers = subparsers()
    for command in DEVICE_COMMANDS:
        device = option(parsers[command], "--device")
        assert device is not None, command
        assert (device.default, device.help) == ("auto", DEVICE_HELP), command


def test_top_level_help_says_what_each_command_takes(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    flat = " ".join(capsys.readouterr().out.split())
    parsers = subparsers()
    for name, (_module, takes, what) in COMMANDS.items():
        assert f"{name} {takes} — {what}" if takes else f"{name} {what}" in flat, name
        for action in parsers[name]._actions:
            if action.option_strings:
                if action.required:
                    assert action.option_strings[0] in takes or action.option_strings[-1] in takes, name
                continue
            if action.choices:
                assert all(c in takes for c in action.choices), (name, action.choices)
            else:
                shown = action.metavar or action.dest.upper()
                assert shown + ("..." if action.nargs == "+" else "") in takes, (name, shown)
    score = re.search(r"score (.*?) — ", flat).group(1)
    assert score.split()[0] == "FILE.mcap..."  # one file or several sequences
    assert "MCAP files" not in flat.split("score", 1)[1].split("replay", 1)[0]
