"""Load the fused CPU splat kernel, compiling it once with torch.utils.cpp_extension (ninja).

The build directory is ``<repo>/.build/torch_extensions/<name>`` (ignored by git); the name carries a hash
of the source and of the CPU model, so a copy of the checkout on another machine does not reuse binaries
tuned for this one. ``python -m gem_core.kernels.build`` compiles ahead of time.
"""

from __future__ import annotations

import functools
import hashlib
import platform
import warnings
from pathlib import Path
from types import ModuleType

__all__ = ["cpu_splat_extension", "build_directory", "compile_cpu_splat"]

_SOURCE = Path(__file__).with_name("splat_cpu.cpp")
_REPO_ROOT = Path(__file__).resolve().parents[2]


def _cpu_signature() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            lines = [ln for ln in f if ln.startswith(("model name", "flags"))][:2]
    except OSError:
        lines = []
    return platform.machine() + "".join(lines)


def _extension_name() -> str:
    digest = hashlib.sha1(_SOURCE.read_bytes() + _cpu_signature().encode()).hexdigest()[:10]
    return f"gem_splat_cpu_{digest}"


def build_directory() -> Path:
    """Where the compiled kernel lives: ``<repo>/.build/torch_extensions/<name>``."""
    return _REPO_ROOT / ".build" / "torch_extensions" / _extension_name()


def compile_cpu_splat(verbose: bool = False) -> ModuleType:
    from torch.utils.cpp_extension import load

    directory = build_directory()
    directory.mkdir(parents=True, exist_ok=True)
    flags = ["-O3", "-fopenmp", "-ffp-contract=fast"]
    if platform.machine() in ("x86_64", "AMD64"):
        flags.append("-march=native")
    return load(name=_extension_name(), sources=[str(_SOURCE)], extra_cflags=flags, extra_ldflags=["-fopenmp"],
                build_directory=str(directory), verbose=verbose)


@functools.lru_cache(maxsize=1)
def cpu_splat_extension() -> ModuleType | None:
    """The compiled CPU kernel module (functions ``forward`` and ``backward``), or None if it cannot be built.

    A failed build warns once per process and is not retried; callers fall back to the torch path.
    """
    try:
        return compile_cpu_splat()
    except (RuntimeError, OSError, ImportError, ValueError) as err:  # compiler missing, build error, load error
        warnings.warn(f"gem_core.kernels: the C++ splat kernel could not be built ({err}); "
                      "falling back to the torch splat path", RuntimeWarning, stacklevel=2)
        return None


