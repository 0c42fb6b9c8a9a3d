"""The wheel ships every file the packages read at run time: weights, the OPC UA NodeSet, the dashboard.

Built as pip builds it, from a copy of the source (setuptools builds in place, and the source tree must not collect a
``build/`` directory whose stale copies an import could pick up), then compared file by file with the source.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile

from test_api_support import REPO

PACKAGES = ("api_schemas", "drivers", "processing", "service")


def _source_files() -> dict[str, bytes]:
    return {path.relative_to(REPO).as_posix(): path.read_bytes()
            for package in PACKAGES for path in (REPO / package).rglob("*")
            if path.is_file() and "__pycache__" not in path.parts}


def test_the_wheel_holds_every_file_of_the_packages_byte_for_byte(tmp_path):
    source = tmp_path / "source"
    for package in PACKAGES:
        shutil.copytree(REPO / package, source / package, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(tmp_path), str(source)], check=True, cwd=tmp_path, timeout=300)
    wheel, = tmp_path.glob("omm3d-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        shipped = {name: archive.read(name) for name in archive.namelist() if name.split("/")[0] in PACKAGES}
    expected = _source_files()
    assert sorted(set(expected) - set(shipped)) == []  # e.g. a new weights file without its package-data line
    assert [name for name in expected if shipped[name] != expected[name]] == []
    assert {"processing/afva_prior.pt", "service/opcua/Opc.Ua.MachineVision.NodeSet2.xml",
            "service/static/index.html"} <= set(shipped) and any(n.endswith(".pt") and "superres" in n
                                                                  for n in shipped)
