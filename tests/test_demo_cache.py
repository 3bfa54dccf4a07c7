"""The demo's step cache (tools/demo.py's Runner, also the accuracy benchmark's): a step is keyed on the
code it runs, its command and settings, and its inputs, so new code re-runs it and what follows it."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from tools import demo
from tools.demo import GENERATOR_CODE, UNLOC_CODE, Runner

GENERATE = """import sys
from pathlib import Path
out = Path(sys.argv[1])
out.mkdir(parents=True, exist_ok=True)
(out / "frames.txt").write_text("frames")
with open(sys.argv[2], "a") as log:
    log.write("generate\\n")
"""
CONVERT = """import sys
from pathlib import Path
Path(sys.argv[2]).write_text(Path(sys.argv[1], "frames.txt").read_text() + " as mcap")
with open(sys.argv[3], "a") as log:
    log.write("convert\\n")
"""


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    """A checkout in miniature: the two packages, the generator and a tool no step depends on."""
    root = tmp_path / "checkout"
    for rel, text in (("unloc_core/geometry.py", "X = 1\n"), ("unloc_stream/cli/main.py", "Y = 1\n"),
                      ("unloc_stream/data/extrinsics.json", "{}\n"), ("tools/synth/generate.py", GENERATE),
                      ("tools/fixtures/oxford.py", "Z = 1\n"), ("tools/bench/other.py", "W = 1\n")):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)
    (root / "unloc_core" / "__pycache__").mkdir()
    (root / "unloc_core" / "__pycache__" / "geometry.cpython-311.pyc").write_bytes(b"x")
    return root


def run(tree: Path, out: Path, capsys: pytest.CaptureFixture[str], explicit: bool = True
        ) -> tuple[str, list[str]]:
    """The two-step chain of the demo (generate, then convert what it wrote); what it printed, what ran."""
    log = out / "log.txt"
    seq, mcap = out / "data" / "seq", out / "drive.mcap"
    r = Runner(out, 2, force=False, root=tree)
    gen = [sys.executable, str(tree / "tools" / "synth" / "generate.py"), str(seq), str(log)]
    conv = [sys.executable, "-c", CONVERT, str(seq), str(mcap), str(log)]
    if explicit:
        r.step("generate", "generate", [seq], None, gen, code=GENERATOR_CODE)
        r.step("convert", "convert", [mcap], {"compression": "none"}, conv, inputs=[seq], code=UNLOC_CODE)
    else:  # as tools/bench/accuracy.py calls it: the code and the chain from the command
        r.step("generate", "generate", [seq], None, gen)
        r.step("convert", "convert", [mcap], {"compression": "none"}, conv)
    ran = log.read_text().split() if log.exists() else []
    log.unlink(missing_ok=True)
    return capsys.readouterr().out, ran


@pytest.mark.parametrize("explicit", [True, False])
def test_new_code_reruns_the_step_and_everything_after_it(tree: Path, tmp_path: Path, capsys,
                                                          explicit: bool) -> None:
    out = tmp_path / "out"
    text, ran = run(tree, out, capsys, explicit)
    assert ran == ["generate", "convert"] and "steps from the cache: none of 2" in text
    text, ran = run(tree, out, capsys, explicit)
    assert ran == [] and text.count(": cached") == 2
    assert "steps from the cache: 2 of 2 (1 generate, 2 convert)" in text
    # The generator changes: it runs again, and so does the conversion of what it writes.
    (tree / "tools" / "synth" / "generate.py").write_text(GENERATE + "# faster\n")
    text, ran = run(tree, out, capsys, explicit)
    assert ran == ["generate", "convert"], text
    assert "[1/2] generate ... (run again: new code)" in text
    assert "[2/2] convert ... (run again: new inputs)" in text
    # A change in a package re-runs the steps that run it (both: the generator imports from them too).
    (tree / "unloc_stream" / "cli.py").write_text("Y = 2\n")
    assert run(tree, out, capsys, explicit)[1] == ["generate", "convert"]
    # A package's data file is part of its code.
    (tree / "unloc_stream" / "data" / "extrinsics.json").write_text('{"x": 1}\n')
    assert run(tree, out, capsys, explicit)[1] == ["generate", "convert"]
    # Code no step runs, and compiled caches, change nothing.
    (tree / "tools" / "bench" / "other.py").write_text("W = 2\n")
    (tree / "unloc_core" / "__pycache__" / "geometry.cpython-311.pyc").write_bytes(b"y")
    assert run(tree, out, capsys, explicit)[1] == []


def test_a_conversion_change_keeps_the_generated_data(tree: Path, tmp_path: Path, capsys) -> None:
    """The generator does not run tools/bench, and the conversion does not run tools/synth."""
    out = tmp_path / "out"
    run(tree, out, capsys)
    (tree / "tools" / "fixtures" / "oxford.py").write_text("Z = 2\n")  # the generator's, not convert's
    text, ran = run(tree, out, capsys)
    assert ran == ["generate", "convert"]  # convert re-runs only because its input was made again
    assert "[2/2] convert ... (run again: new inputs)" in text


def test_settings_command_and_missing_outputs_rerun(tree: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    run(tree, out, capsys)
    (out / "drive.mcap").unlink()
    text, ran = run(tree, out, capsys)
    assert ran == ["convert"] and "(run again: an output is missing)" in text
    assert "steps from the cache: 1 of 2 (1 generate)" in text


def test_a_copied_work_folder_stays_cached(tree: Path, tmp_path: Path, capsys) -> None:
    import shutil

    out = tmp_path / "out"
    run(tree, out, capsys)
    shutil.copytree(out, tmp_path / "moved")
    text, ran = run(tree, tmp_path / "moved", capsys)
    assert ran == [] and text.count(": cached") == 2


def test_the_demo_keys_every_step_on_its_code_and_inputs(tmp_path: Path, monkeypatch) -> None:
    """run_demo's own steps: every one on the packages' code, generation also on tools/synth, and each
    later step on the files earlier steps wrote."""
    calls: list[dict] = []

    class Recorder:
        def __init__(self, out: Path, total: int, force: bool) -> None:
            self.total = total
            out.mkdir(parents=True, exist_ok=True)

        def step(self, key, title, outputs, params, cmd, inputs=(), code=None, call=None) -> bool:
            calls.append({"key": key, "outputs": outputs, "cmd": [str(c) for c in cmd],
                          "inputs": [Path(i) for i in inputs], "code": code, "call": call})
            return True

    monkeypatch.setattr(demo, "Runner", Recorder)
    demo.run_demo(tmp_path / "out", tiny=True)
    assert len(calls) >= 8
    written: set[Path] = set()
    for call in calls:
        generates = any("tools/synth" in c for c in call["cmd"])
        assert call["code"] == (GENERATOR_CODE if generates else UNLOC_CODE), call["key"]
        used = set(call["inputs"]) | {Path(c) for c in call["cmd"]} & written
        assert generates or used & written, f"{call['key']} names none of the files earlier steps wrote"
        assert set(call["inputs"]) <= written, call["key"]
        written |= {Path(o) for o in call["outputs"]}
    by_key = {c["key"]: c for c in calls}
    # the library does the work; the live pipeline's three processes are unloc pipeline's, as a user runs them
    by_cli = {c["key"] for c in calls if c["call"] is None}
    assert by_cli == {"generate-train", "generate-test", "generate-val", "pipeline"}
    out = (tmp_path / "out").resolve()
    assert set(by_key["train"]["inputs"]) == {out / "train.mcap", out / "val.mcap"}
    assert {out / "model.pt", out / "test.mcap"} <= set(by_key["score"]["inputs"])


def test_the_accuracy_benchmark_trains_through_the_library(tmp_path: Path, monkeypatch) -> None:
    """The benchmark's train step calls unloc's train() with the train drives, the val drive and the
    recipe, and converts and scores through the library too (its steps recorded, not run; the first score
    step stops it)."""
    from tools.bench import accuracy

    trained: list[object] = []

    class Recorder:
        def __init__(self, out: Path, total: int, force: bool) -> None:
            out.mkdir(parents=True, exist_ok=True)

        def step(self, key, title, outputs, params, cmd, inputs=(), code=None, call=None) -> bool:
            assert key.startswith("generate") or call is not None, f"{key}: runs the CLI"
            if key.startswith("score"):
                raise demo.DemoError("stop after training")
            for p in outputs:
                p.parent.mkdir(parents=True, exist_ok=True)
                p.touch()  # the next steps stat the files this one writes
            if key == "train":
                call()
            return True

    monkeypatch.setattr(accuracy, "Runner", Recorder)
    monkeypatch.setattr(accuracy, "train", trained.append)
    assert accuracy.main(["--out", str(tmp_path / "acc"), "--train-drives", "2"]) == 2
    (settings,) = trained
    assert [p.name for p in settings.files] == ["accuracy-train-1.mcap", "accuracy-train-2.mcap"]
    assert [p.name for p in settings.val] == ["accuracy-val.mcap"] and settings.epochs == 1
    assert settings.lr == demo.CPU_TRAIN_RECIPE["lr"] and settings.device == "cpu"
