"""What `pip install .` gives a user: the declared dependencies, the metadata, a wheel that works alone."""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from importlib.metadata import distribution, packages_distributions
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from unloc_stream.cli.main import COMMANDS, main

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("unloc_core", "unloc_stream")
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
# Imported only when present, with a fallback when not (unloc_core/sparse.py): no dependency of the package.
OPTIONAL_IMPORTS = {"spconv"}


def imported_modules() -> set[str]:
    """Every absolute module name an import statement of the two packages names, at any depth (function
    bodies included: command modules import torch, zenoh and foxglove inside `run()`)."""
    names: set[str] = set()
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    names.update(alias.name for alias in node.names)
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names.add(node.module)
    return names


def third_party_distributions() -> set[str]:
    """The distributions the packages' imports come from (standard library and the packages left out)."""
    owners = packages_distributions()
    out: set[str] = set()
    for name in imported_modules():
        top = name.split(".")[0]
        if top in sys.stdlib_module_names or top in {*PACKAGES, "__future__", *OPTIONAL_IMPORTS}:
            continue
        assert top in owners, f"{top} is imported but no installed distribution provides it"
        out.update(canonicalize_name(d) for d in owners[top])
    return out


def declared(extra: str | None = None) -> dict[str, Requirement]:
    reqs = PYPROJECT["dependencies"] if extra is None else PYPROJECT["optional-dependencies"][extra]
    return {canonicalize_name(r.name): r for r in map(Requirement, reqs)}


def test_runtime_dependencies_are_exactly_what_the_packages_import() -> None:
    """A command's import never needs the dev extra (foxglove-sdk for `unloc view` did), and nothing is
    installed that no module imports (mcap-protobuf-support was)."""
    assert set(declared()) == third_party_distributions()
    assert not set(declared()) & set(declared("dev"))


def test_lock_pins_every_declared_dependency_and_only_what_they_need() -> None:
    """requirements.lock, which `make setup` installs, agrees with pyproject: every runtime and dev
    requirement pinned at a version its specifier allows, and no pin that no requirement pulls in."""
    lock = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        name, _, ver = line.strip().partition("==")
        lock[canonicalize_name(name)] = ver
    wanted = {**declared(), **declared("dev")}
    for name, req in wanted.items():
        assert name in lock, f"{name} is declared in pyproject.toml but not pinned in requirements.lock"
        assert req.specifier.contains(lock[name], prereleases=True), (name, str(req.specifier), lock[name])
    closure, todo = set(), list(wanted)
    while todo:  # what the declared requirements pull in, from the installed distributions' metadata
        name = todo.pop()
        if name in closure:
            continue
        closure.add(name)
        for text in distribution(name).requires or []:
            req = Requirement(text)
            if req.marker is None or req.marker.evaluate({"extra": ""}):
                todo.append(canonicalize_name(req.name))
    assert set(lock) - closure - {"setuptools", "pip", "wheel"} == set()


def test_metadata_licence_urls_classifiers_and_typing_markers() -> None:
    assert PYPROJECT["license"] == "MIT" and PYPROJECT["license-files"] == ["LICENSE"]
    licence = (ROOT / "LICENSE").read_text()
    assert licence.startswith("MIT License") and "Permission is hereby granted, free of charge" in licence
    assert all(url.startswith("https://") for url in PYPROJECT["urls"].values()) and PYPROJECT["urls"]
    classifiers = PYPROJECT["classifiers"]
    assert "Typing :: Typed" in classifiers and "Programming Language :: Python :: 3.11" in classifiers
    assert not [c for c in classifiers if c.startswith("License ::")]  # the licence expression says it
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    for package in PACKAGES:
        assert (ROOT / package / "py.typed").is_file() and "py.typed" in data[package]


def test_version_flag_prints_the_distributions_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out.strip() == f"unloc {PYPROJECT['version']}"


def test_the_wheel_alone_in_a_clean_venv_runs_every_command(tmp_path: Path) -> None:
    """Proves that `pip install unloc-*.whl` into a venv with nothing else in it (no system site packages,
    no dev extra, no checkout on the path) resolves every dependency from the configured index and gives
    a working `unloc`: `--version`, every command's `--help`, and an import of every module any import
    statement of the installed packages names (the function-level ones too, which `--help` never runs,
    such as `unloc view`'s foxglove). The wheel is built from a copy of the files a source
    distribution carries, so a file missing from it (a py.typed, a data file) fails here. About a
    minute on 2 cores, most of it unpacking torch."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for package in PACKAGES:
        shutil.copytree(ROOT / package, src / package, ignore=shutil.ignore_patterns("__pycache__"))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                    "-w", str(tmp_path / "dist"), str(src)], check=True, env=env, capture_output=True)
    (wheel,) = (tmp_path / "dist").glob("unloc-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        files = set(zf.namelist())
    assert {"unloc_core/py.typed", "unloc_stream/py.typed", "unloc_stream/data/oxford_extrinsics.json",
            f"unloc-{PYPROJECT['version']}.dist-info/licenses/LICENSE"} <= files

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, env=env)
    py, unloc = venv / "bin" / "python", venv / "bin" / "unloc"
    done = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-compile",
                           "--disable-pip-version-check", str(wheel)],
                          env=env, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    run = dict(env=env, capture_output=True, text=True, cwd=tmp_path, timeout=120)

    out = subprocess.run([str(unloc), "--version"], **run)
    assert (out.returncode, out.stdout.strip()) == (0, f"unloc {PYPROJECT['version']}")
    top = subprocess.run([str(unloc), "--help"], **run)
    assert top.returncode == 0 and all(f"    {name}" in top.stdout for name in COMMANDS), top.stdout
    for name in COMMANDS:
        out = subprocess.run([str(unloc), name, "--help"], **run)
        assert out.returncode == 0 and out.stdout.startswith(f"usage: unloc {name}"), (name, out.stderr)

    modules = sorted(m for m in imported_modules()
                     if m.split(".")[0] not in OPTIONAL_IMPORTS and m != "__future__")
    probe = ("import importlib, sys\nbad = []\nfor m in sys.argv[1:]:\n    try:\n"
             "        importlib.import_module(m)\n    except Exception as exc:\n"
             "        bad.append(f'{m}: {exc!r}')\nprint('\\n'.join(bad))\n")
    out = subprocess.run([str(py), "-c", probe, *modules], **run)
    assert out.returncode == 0 and out.stdout.strip() == "", out.stdout + out.stderr
    where = subprocess.run([str(py), "-c", "import unloc_stream; print(unloc_stream.__file__)"], **run)
    assert re.match(re.escape(str(venv)), where.stdout.strip()), where.stdout
