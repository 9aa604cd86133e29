"""Reading a rosbag2 that may be truncated, corrupt or hostile: every failure is one sentence naming the bag.

rosbags raises whatever its storage layer meets (AnyReaderError for a bad MCAP footer, a zstd error for a
damaged chunk, sqlite3.DatabaseError, struct.error, ...), some only half-way through the messages. The bag
tools read through :func:`open_bag` and :func:`bag_messages`, which turn each of those into
:class:`BagReadError` (a ValueError) with the bag's path, so that ``gem-replay`` and ``gem-bag-infer``
print one ``error:`` line instead of a traceback. :func:`bag_messages` also refuses an empty connection
list (rosbags reads *every* message for ``connections=[]``).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader

from bags.typestore import bag_typestore


class BagReadError(ValueError):
    """A bag that cannot be read (truncated, corrupt, not a rosbag2); the message names the bag."""


def _why(exc: BaseException) -> str:
    first = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {first[0] if first else 'no detail'}"


def open_bag(bag: Path) -> AnyReader:
    """An opened AnyReader of ``bag`` (rosbag2 folder) with the project's typestore; close it when done.

    Raises:
        BagReadError: the bag cannot be opened (no or bad metadata, truncated or corrupt storage file).
    """
    reader = AnyReader([Path(bag)], default_typestore=bag_typestore())
    try:
        reader.open()
    except Exception as exc:  # a storage layer's error of any type: the file is at fault, not the caller
        raise BagReadError(f"bag {bag} cannot be opened (truncated or corrupt?): {_why(exc)}") from exc
    return reader


def bag_messages(reader: AnyReader, connections: Sequence[Any], bag: Path) -> Iterator[tuple[Any, int, bytes]]:
    """(connection, bag time ns, raw CDR) of the given connections in time order.

    Raises:
        ValueError: ``connections`` is empty (nothing selected).
        BagReadError: the storage fails part-way (a damaged chunk, a truncated file).
    """
    if not connections:
        raise ValueError(f"no topic of bag {bag} is selected: nothing to read")
    it = reader.messages(connections=list(connections))
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except Exception as exc:  # see open_bag
            raise BagReadError(f"bag {bag} is truncated or corrupt: {_why(exc)}") from exc
        yield item


def deserialize(reader: AnyReader, raw: bytes, msgtype: str, bag: Path) -> Any:
    """One message of ``msgtype`` from its CDR bytes.

    Raises:
        BagReadError: the bytes do not decode as ``msgtype``.
    """
    try:
        return reader.deserialize(raw, msgtype)
    except Exception as exc:  # rosbags' deserialisers raise struct.error, IndexError, ...
        raise BagReadError(f"bag {bag}: a {msgtype} message does not decode (corrupt?): {_why(exc)}") from exc


__all__ = ["BagReadError", "open_bag", "bag_messages", "deserialize"]
