"""Names from a dataset, a bag or a prediction folder become file paths only through here.

A scene name, a sample token or a sample_data ``filename`` is data, not a path: ``../../victim`` or
``/etc`` in scene.json must not make a tool read or write outside the folder it was given. Both
functions normalise the joined path (``..`` resolved lexically, as the OS would) and compare it with
the root; a name that climbs out, is absolute, empty or holds a NUL byte is refused with
:class:`UnsafePathError` naming the name, where it came from and the root. Symlinks that the dataset's
owner placed inside the root (``gts -> /data/occ3d/gts``) are followed as usual: only names are checked.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["UnsafePathError", "path_inside", "safe_component"]


class UnsafePathError(ValueError):
    """A name taken from input data would lead outside its root folder."""


def safe_component(name: str, what: str) -> str:
    """``name`` if it is one plain path component (a folder or file name), else :class:`UnsafePathError`.

    Args:
        name: e.g. a scene name used as a bag folder name.
        what: where the name came from, for the message ("scene name in .../scene.json").
    """
    if not isinstance(name, str) or not name or name in (".", "..") or "/" in name or "\\" in name or "\x00" in name:
        raise UnsafePathError(f"{what} {name!r} is not a plain file name (no '/', '\\', '..', '.', NUL, not "
                              "empty): refused, as a path it could lead outside its folder")
    return name


def path_inside(root: str | Path, *parts: str, what: str) -> Path:
    """``root / parts...``, checked to stay strictly inside ``root``.

    Args:
        root: the folder the data lives in (a dataset root, ``<root>/gts``, an output folder).
        parts: names from the data (relative; ``/`` inside a part is allowed, ``..`` that climbs out is not).
        what: where the names came from, for the message.

    Returns:
        The joined path (not resolved, so that it reads as the user gave the root).

    Raises:
        UnsafePathError: a part is absolute, empty or has a NUL byte, or the joined path is not inside root.
    """
    for part in parts:
        if not isinstance(part, str) or not part or "\x00" in part or os.path.isabs(part):
            raise UnsafePathError(f"{what} {part!r} is not a relative name inside {root}: refused")
    base = os.path.normpath(os.path.abspath(root))
    joined = os.path.normpath(os.path.join(base, *parts))
    if os.path.commonpath([base, joined]) != base or joined == base:
        raise UnsafePathError(f"{what} {'/'.join(parts)!r} leads outside {root} (to {joined}): refused")
    return Path(root).joinpath(*parts)
