"""Compile the fused CPU splat kernel ahead of time: ``python -m gem_core.kernels.build``."""

from __future__ import annotations

import sys

from gem_core.kernels.cpu_splat import build_directory, compile_cpu_splat

__all__ = ["main"]


def main() -> int:
    """Compile the kernel; exit status 1 if it fails."""
    try:
        module = compile_cpu_splat(verbose=True)
    except (RuntimeError, OSError, ImportError, ValueError) as err:
        print(f"gem_core.kernels.build: failed: {err}", file=sys.stderr)
        return 1
    print(f"gem_core.kernels.build: ok, {module.__name__} in {build_directory()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
