"""Rewrite the ROS wheels' build-farm include paths in their exported CMake files to this venv's.

The PyPI ROS 2 wheels were built on a manylinux image whose CPython lives in /opt/python/cp311-cp311;
their ``share/*/cmake/*.cmake`` files name that interpreter's include directory and numpy's include
directory, and CMake's generate step fails on paths that don't exist. Idempotent.

Usage: python tools/fix_ros_cmake_paths.py <venv prefix>
"""

from __future__ import annotations

import pathlib
import sys
import sysconfig

import numpy

FARM = "/opt/python/cp311-cp311"


def main() -> int:
    prefix = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else sys.prefix)
    replacements = {
        f"{FARM}/lib/python3.11/site-packages/numpy/_core/include": numpy.get_include(),
        f"{FARM}/include/python3.11": sysconfig.get_paths()["include"],
    }
    changed = 0
    for path in sorted(prefix.glob("share/*/cmake/*.cmake")):
        text = path.read_text()
        new = text
        for old, repl in replacements.items():
            new = new.replace(old, repl)
        if new != text:
            path.write_text(new)
            changed += 1
    print(f"fix_ros_cmake_paths: rewrote {changed} CMake file(s) under {prefix}/share")
    return 0


if __name__ == "__main__":
    sys.exit(main())
