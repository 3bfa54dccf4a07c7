"""The command-line tools that check ROS and MCAP files in tests (pymcap-cli, rosbags-convert)."""

from __future__ import annotations

import subprocess
from pathlib import Path

BIN = Path(__file__).resolve().parents[1] / ".venv" / "bin"


def tool(name: str) -> str:
    """The project venv's copy of a console script, else the one on PATH."""
    return str(BIN / name) if (BIN / name).exists() else name


def to_ros1(ros2: Path, ros1: Path) -> None:
    """Convert a ROS 2 bag folder to a ROS 1 bag with rosbags-convert (which must accept it)."""
    run = subprocess.run([tool("rosbags-convert"), "--src", str(ros2), "--dst", str(ros1)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
