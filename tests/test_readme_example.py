"""The README's Python example runs as printed, on a small drive in the Oxford layout."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tools.fixtures.oxford_sequence import write_oxford_sequence

README = Path(__file__).resolve().parents[1] / "README.md"


def test_the_readme_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) == 1 and len(blocks[0].strip().splitlines()) <= 10
    code = blocks[0]
    folder = re.search(r'convert\("oxford", "([^"]+)"', code)
    assert folder is not None
    write_oxford_sequence(tmp_path / folder.group(1), duration_s=0.5,
                          sensors=("radar", "velodyne_left", "mono_left"))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("UNLOC_CACHE", str(tmp_path / "cache"))  # the prepared-input cache stays in here
    exec(compile(code, str(README), "exec"), {})
    lines = capsys.readouterr().out.strip().splitlines()
    assert "'/velodyne_left'" in lines[0] and "'/unloc/samples'" in lines[0]
    assert "'radar': 4.0" in lines[1]
    assert lines[-1].startswith("('velodyne_left', 'mono_left', 'radar')")
    assert lines[-1].endswith("['C1', 'L1', 'R', 'fused']")
    assert (tmp_path / "scored.mcap").is_file() and (tmp_path / "model.pt").is_file()
