"""Fast splat paths, tested against gem_core.splat's dense reference.

``load(build_if_missing=True)`` imports the prebuilt fused C++/OpenMP CPU kernel (cached under
``.build/torch_extensions`` in the repository), compiling it once when allowed; with
``build_if_missing=False`` it never compiles and returns None with one warning naming ``make setup``.
``cpu_splat_extension()`` is what the splat backends use (no compiling when ``GEM_SPLAT_NO_COMPILE=1``).
"""

from gem_core.kernels.cpu_splat import NO_COMPILE_ENV, build_directory, cpu_splat_extension, library_path, load

__all__ = ["load", "cpu_splat_extension", "build_directory", "library_path", "NO_COMPILE_ENV"]
