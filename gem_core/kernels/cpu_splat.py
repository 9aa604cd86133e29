"""Load the fused CPU splat kernel: import the prebuilt library, or compile it once with torch.utils.cpp_extension.

The build directory is ``<repo>/.build/torch_extensions/<name>`` (ignored by git); the name carries a hash
of the source and of the CPU model, so a copy of the checkout on another machine does not reuse binaries
tuned for this one, and an existing ``<name>.so`` is always built from the current source.
``python -m gem_core.kernels.build`` (run by ``make setup``) compiles ahead of time.

Processes that must never compile (the live node: a compile takes a minute of both cores) load with
``load(build_if_missing=False)``: it imports the prebuilt library directly (no ninja, no lock) or, when
there is none, warns once naming ``make setup`` and returns None, so callers use the torch path. Setting
the environment variable ``GEM_SPLAT_NO_COMPILE=1`` makes :func:`cpu_splat_extension` (the ``"auto"``
splat backend) behave that way. The first load in a process decides: a failed load is not retried.

Compiles are serialised by an ``fcntl.flock`` on ``<build dir>/build.flock``, which the kernel releases when
its holder dies. torch's own ``lock`` file (its FileBaton, which a killed compile leaves behind and which
makes every later compile wait forever) is therefore stale whenever we hold the flock, and is removed.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import importlib.util
import os
import platform
import threading
import time
import warnings
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Iterator

__all__ = ["load", "cpu_splat_extension", "build_directory", "library_path", "compile_cpu_splat",
           "NO_COMPILE_ENV", "MARCH_ENV"]

NO_COMPILE_ENV = "GEM_SPLAT_NO_COMPILE"
"""Environment variable: "1" makes :func:`cpu_splat_extension` load the prebuilt kernel only, never compile."""

_SOURCE = Path(__file__).with_name("splat_cpu.cpp")
_REPO_ROOT = Path(__file__).resolve().parents[2]
_BUILD_HINT = "`make setup` or `python -m gem_core.kernels.build`"
_LOCK_WAIT_S = 900.0  # longest wait for another process's compile before giving up

_state_lock = threading.Lock()
_module: ModuleType | None = None
_failed = False  # a load already failed (and warned) in this process: don't retry


def _cpu_signature() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            lines = [ln for ln in f if ln.startswith(("model name", "flags"))][:2]
    except OSError:
        lines = []
    return platform.machine() + "".join(lines)


MARCH_ENV = "GEM_SPLAT_MARCH"
"""Environment variable: the ``-march`` the kernel is built for (default ``native``: this CPU). E.g.
``x86-64-v3`` (AVX2 + FMA, what an AVX2-only CPU runs) to build and time that code path on an AVX-512 machine;
the library's name carries it, so builds for different targets sit side by side."""


def _flags() -> tuple[str, ...]:
    """-march=native: the kernel's lanes vectorise for this CPU (AVX2 or AVX-512: the host's own instruction set,
    chosen when it is built on the machine that runs it); -mprefer-vector-width=512: use the full AVX-512 width
    where the target has it (GCC otherwise prefers 256-bit vectors on these cores; ignored without AVX-512).
    -fno-trapping-math: floating-point exceptions are never trapped here, so GCC may turn the lanes' selects
    (clamps, the cut-off test) into blends; without it GCC 12 left the AVX2 build's lane loop scalar (AVX-512
    has masked instructions and was vectorised either way). Values are unchanged: no reassociation, no fast-math."""
    base = ("-O3", "-fopenmp", "-ffp-contract=fast", "-fno-trapping-math")
    if platform.machine() not in ("x86_64", "AMD64"):
        return base
    march = os.environ.get(MARCH_ENV, "") or "native"
    return (*base, f"-march={march}", "-mprefer-vector-width=512")


def _extension_name() -> str:
    key = _SOURCE.read_bytes() + _cpu_signature().encode() + " ".join(_flags()).encode()
    digest = hashlib.sha1(key).hexdigest()[:10]
    return f"gem_splat_cpu_{digest}"


def build_directory() -> Path:
    """Where the compiled kernel lives: ``<repo>/.build/torch_extensions/<name>``."""
    return _REPO_ROOT / ".build" / "torch_extensions" / _extension_name()


def library_path() -> Path:
    """The compiled library of the current source: ``build_directory() / "<name>.so"`` (may not exist)."""
    return build_directory() / f"{_extension_name()}.so"


def _import_library(path: Path) -> ModuleType:
    """Import a compiled extension module from ``path`` (never compiles). Raises ImportError / OSError."""
    import torch  # noqa: F401  (the library links against libtorch, which must be loaded first)

    spec = importlib.util.spec_from_file_location(_extension_name(), path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import the splat kernel from {path}")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for name in ("forward", "sparse_forward", "backward"):
        if not hasattr(module, name):
            raise ImportError(f"{path} lacks the kernel function {name!r} (built from an older source?)")
    return module


@contextmanager
def _build_lock(directory: Path, wait_s: float = _LOCK_WAIT_S) -> Iterator[None]:
    """Hold the exclusive compile lock of ``directory``, removing a stale torch FileBaton ``lock`` file."""
    with open(directory / "build.flock", "a+", encoding="utf-8") as f:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as err:
                if err.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                if time.monotonic() > deadline:
                    raise RuntimeError(f"another process has held {directory / 'build.flock'} for over "
                                       f"{wait_s:.0f} s (a hung compile?)") from None
                time.sleep(0.5)
        try:
            baton = directory / "lock"
            if baton.exists():
                # Every compile takes the flock first, so a baton seen while we hold it belongs to a dead process.
                baton.unlink()
                warnings.warn(f"gem_core.kernels: removed a stale build lock {baton} left by a killed compile",
                              RuntimeWarning, stacklevel=3)
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def compile_cpu_splat(verbose: bool = False) -> ModuleType:
    """Compile (if the library of the current source is missing or broken) and import the kernel.

    Raises:
        RuntimeError / OSError / ImportError: the compiler is missing, the build fails, or a concurrent compile
            hangs for longer than 15 minutes.
    """
    from torch.utils.cpp_extension import load as torch_load

    directory = build_directory()
    directory.mkdir(parents=True, exist_ok=True)
    with _build_lock(directory):
        library = library_path()
        if library.exists():  # built meanwhile by another process, or a broken leftover
            try:
                return _import_library(library)
            except (ImportError, OSError):
                library.unlink()  # ninja would consider it up to date
        flags = list(_flags())
        return torch_load(name=_extension_name(), sources=[str(_SOURCE)], extra_cflags=flags,
                          extra_ldflags=["-fopenmp"], build_directory=str(directory), verbose=verbose)


def load(build_if_missing: bool = True) -> ModuleType | None:
    """The compiled CPU kernel module (``forward``, ``sparse_forward``, ``backward``), or None.

    Args:
        build_if_missing: compile when the prebuilt library of the current source is missing or cannot be
            imported; False never compiles (for processes that must not: the node).

    Returns:
        The module, cached for the process; None (after one RuntimeWarning per process) when it is not built
        and ``build_if_missing`` is False, or when the build fails. A failed load is not retried.
    """
    global _module, _failed
    with _state_lock:
        if _module is not None or _failed:
            return _module
        library = library_path()
        if library.exists():
            try:
                _module = _import_library(library)
                return _module
            except (ImportError, OSError) as err:
                problem = f"the prebuilt C++ splat kernel {library} cannot be loaded ({err})"
        else:
            problem = f"the C++ splat kernel is not built ({library} is missing)"
        if not build_if_missing:
            _failed = True
            warnings.warn(f"gem_core.kernels: {problem}; not compiling in this process, falling back to the torch "
                          f"splat path (slower). Build it with {_BUILD_HINT}.", RuntimeWarning, stacklevel=2)
            return None
        try:
            _module = compile_cpu_splat()
        except (RuntimeError, OSError, ImportError, ValueError) as err:  # compiler missing, build or load error
            _failed = True
            warnings.warn(f"gem_core.kernels: the C++ splat kernel could not be built ({err}); falling back to the "
                          f"torch splat path. Retry with {_BUILD_HINT}.", RuntimeWarning, stacklevel=2)
        return _module


def cpu_splat_extension() -> ModuleType | None:
    """The kernel for the ``"auto"`` and ``"cpp"`` backends: ``load(build_if_missing=...)`` where compiling is
    allowed unless the environment sets ``GEM_SPLAT_NO_COMPILE=1``."""
    return load(build_if_missing=os.environ.get(NO_COMPILE_ENV, "") not in ("1", "true", "yes"))
