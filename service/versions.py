"""Versions recorded with every measurement, so a result says what produced it."""

from __future__ import annotations

import platform
from importlib import metadata


def software_version() -> str:
    try:
        return metadata.version("omm3d")
    except metadata.PackageNotFoundError:
        # Running from a checkout that is not pip-installed (tests, development).
        return "0+source"


def versions() -> dict[str, str]:
    found = {"omm3d": software_version(), "python": platform.python_version()}
    for name in ("numpy", "scipy", "opencv-python-headless", "torch", "fastapi", "pydantic", "tifffile",
                 "plyfile", "harvesters"):
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found
