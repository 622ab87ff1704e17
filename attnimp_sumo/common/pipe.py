"""Message framing of the pipes between processes: length-prefixed pickles, written and read here only.

A frame is an 8-byte little-endian length followed by a pickle (protocol 5). Both ends of the scorer
pipe (the co-simulation's client and the scorer process) and the co-simulation's holders use it:
:func:`write_message` / :func:`read_message` on blocking streams, :class:`FrameReader` for a reader
that takes whatever bytes a non-blocking ``os.read`` returned.
"""

from __future__ import annotations

import pickle
import struct
from typing import Any, BinaryIO

HEADER = struct.Struct("<Q")


def encode(obj: Any) -> bytes:
    """One frame holding ``obj``."""
    data = pickle.dumps(obj, protocol=5)
    return HEADER.pack(len(data)) + data


def write_message(fh: BinaryIO, obj: Any) -> None:
    """One frame on a binary stream, flushed."""
    fh.write(encode(obj))
    fh.flush()


def read_message(fh: BinaryIO) -> Any:
    """The next message of a binary stream; raises EOFError at the end of the stream."""
    head = fh.read(HEADER.size)
    if len(head) < HEADER.size:
        raise EOFError
    n = HEADER.unpack(head)[0]
    data = fh.read(n)
    if len(data) < n:
        raise EOFError
    return pickle.loads(data)


class FrameReader:
    """Frames out of a byte stream that arrives in arbitrary chunks."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, chunk: bytes) -> list[Any]:
        """Add ``chunk``; return the messages now complete, in order."""
        self._buf += chunk
        out = []
        while len(self._buf) >= HEADER.size:
            n = HEADER.unpack(self._buf[: HEADER.size])[0]
            if len(self._buf) < HEADER.size + n:
                break
            out.append(pickle.loads(bytes(self._buf[HEADER.size: HEADER.size + n])))
            del self._buf[: HEADER.size + n]
        return out
