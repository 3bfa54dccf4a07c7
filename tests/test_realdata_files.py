"""The real sample files are part of the project: present, unchanged, documented, and read from here only."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

from tools.fixtures.realdata import REALDATA

ROOT = Path(__file__).resolve().parents[1]
SHA256 = {
    "apollo-southbay/apollo_21_36822.pcd": "0beb41ea9d433e6965ebd021cb0d357b06f6028b266fb58c1c838009b23d95c5",
    "apollo-southbay/apollo_21_38908.pcd": "b4b3d7a80bd12e6cbc9fe5784fdd46ecd6cf329d8c236fc8b0caa94a78de7472",
    "apollo-southbay/apollo_pair_gt.txt": "fc4033e1db724a309b05799695a2495cbaed9e7466c447425d27a381a2066d6e",
    "kitti-poses/KITTI_00_gt.txt": "90791a4113df979b149fa9e1104e960ea59f525a8318a202dbb6aec1a3d88793",
    "kitti-poses/KITTI_00_gt_times.txt": "99a2899466cdc28dd292b4856d214a8b0aab035b91b02bb6afcb4ff363e7d421",
    "kitti-velodyne/kitti_object_000008_fov.bin":
        "3b9de6cc966534900f6a1bdc93b21772e47a334eb2ef18082021956520d902d1",
    "kitti-velodyne/semantickitti_seq00_000000_50pts.bin":
        "637770bb4caba212f4e2e4c33c30efbd220de95deeedf525bef004e5c72eeb88",
    "oxford-radar/1547120953445209.png": "64dc4ec2b403bf8bf32c76a6b384eefccda8cf749ebbd1d12db60c5e92b3fa16",
    "oxford-radar/1547131046353776.png": "6a3fd51272c6d820065804e53f9a07803c224b3d211ac46f73d0fa2444631703",
    "oxford-radar/1547131046606586.png": "81547151c8ffcdcf04f6c047ee749793ef7b96ae789e284744801e803e9936c4",
    "oxford-radar/1547131050856549.png": "cc60859154c657451000e7fb6852a7e2d7721188358640d4e54aece969dd0e97",
    "oxford-radar/1547131051108813.png": "206751b41b9c58f2fb39ee3df47442b0420981980d486f968f65709de3331539",
}


def test_every_real_sample_is_in_the_repository_unchanged() -> None:
    assert REALDATA == ROOT / "tests" / "data" / "realdata"
    found = {p.relative_to(REALDATA).as_posix() for p in REALDATA.rglob("*")
             if p.is_file() and p.name not in ("README.md", "LICENSE")}
    assert found == set(SHA256)
    for name, digest in SHA256.items():
        assert hashlib.sha256((REALDATA / name).read_bytes()).hexdigest() == digest, name


def test_the_readme_names_each_files_dataset_and_licence() -> None:
    text = (REALDATA / "README.md").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| `")]
    named = {Path(name).name for row in rows for name in re.findall(r"`([^`]+)`", row.split("|")[1])}
    assert named == {Path(n).name for n in SHA256}
    licences = {"oxford-radar": "CC BY-NC-SA 4.0", "apollo-southbay": "non-commercial",
                "kitti-poses": "CC BY-NC-SA 3.0", "kitti-velodyne": "CC BY-NC-SA 3.0"}
    for row in rows:
        folder = re.findall(r"`([^`]+)`", row)[0].split("/")[0]
        assert licences[folder] in row, row
    for folder in ("apollo-southbay", "kitti-poses", "kitti-velodyne"):  # the Oxford repository has none
        assert (REALDATA / folder / "LICENSE").is_file()


def test_no_test_or_tool_reads_a_folder_beside_the_clone() -> None:
    """Nothing reads ../shared: a clone with nothing beside it has all it needs."""
    pattern = re.compile(r"""["']shared["']\s*/|\.\./shared|parents\[\d\]\s*/\s*["']shared""")
    offenders = [str(p.relative_to(ROOT)) for folder in ("tests", "tools", "unloc_stream", "unloc_core")
                 for p in (ROOT / folder).rglob("*.py")
                 if p.name != Path(__file__).name and pattern.search(p.read_text())]
    assert offenders == []
