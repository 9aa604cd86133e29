"""Fast splat paths, tested against gem_core.splat's dense reference.

``cpu_splat_extension()`` compiles (once, cached under ``.build/torch_extensions`` in the repository) and
returns the fused C++/OpenMP CPU kernel, or None with a single warning when it cannot be built.
"""

from gem_core.kernels.cpu_splat import cpu_splat_extension, build_directory

__all__ = ["cpu_splat_extension", "build_directory"]
