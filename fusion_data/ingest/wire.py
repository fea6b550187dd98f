"""A cursor over serialised ROS messages: ROS1 (packed, little-endian) and CDR (aligned, either endianness).

The decoders use it to read the small header of a large message (a point
cloud, a Livox scan) field by field and then view the big array in place,
without building one Python object per element as a generic deserialiser
does.
"""

from __future__ import annotations

import struct

from fusion_data.errors import InputError


class WireError(InputError):
    """A message's bytes end early or hold an impossible value."""


class Cursor:
    """Reads primitive fields in order from one serialised message.

    Args:
        data: the message bytes (for CDR including the 4-byte encapsulation header).
        cdr: CDR (ROS2) rather than ROS1 serialisation.
    """

    def __init__(self, data: bytes | memoryview, cdr: bool) -> None:
        self.buf = memoryview(data).cast("B")
        self.cdr = cdr
        if cdr:
            if len(self.buf) < 4:
                raise WireError("CDR message shorter than its 4-byte header")
            self.little = self.buf[1] == 1  # 0x0001 CDR_LE, 0x0000 CDR_BE
            self.base = 4
        else:
            self.little = True
            self.base = 0
        self.pos = self.base
        self.order = "<" if self.little else ">"

    def _align(self, n: int) -> None:
        if self.cdr:
            self.pos += -(self.pos - self.base) % n

    def _take(self, fmt: str, size: int) -> tuple:
        self._align(size)
        end = self.pos + size
        if end > len(self.buf):
            raise WireError(f"message ends at byte {len(self.buf)}, expected at least {end}")
        out = struct.unpack_from(self.order + fmt, self.buf, self.pos)
        self.pos = end
        return out

    def u8(self) -> int:
        return self._take("B", 1)[0]

    def u32(self) -> int:
        return self._take("I", 4)[0]

    def i32(self) -> int:
        return self._take("i", 4)[0]

    def u64(self) -> int:
        return self._take("Q", 8)[0]

    def string(self) -> str:
        n = self.u32()
        end = self.pos + n
        if end > len(self.buf):
            raise WireError(f"string of {n} bytes runs past the message end ({len(self.buf)})")
        raw = bytes(self.buf[self.pos : end])
        self.pos = end
        return (raw[:-1] if self.cdr and raw.endswith(b"\0") else raw).decode("utf-8", "replace")

    def stamp_ns(self) -> int:
        """A builtin time (sec, nsec) as integer nanoseconds."""
        sec = self.i32() if self.cdr else self.u32()
        return sec * 1_000_000_000 + self.u32()

    def header(self) -> tuple[int, str]:
        """std_msgs/Header: (stamp in ns, frame_id); ROS1's seq is skipped."""
        if not self.cdr:
            self.u32()
        stamp = self.stamp_ns()
        return stamp, self.string()

    def block(self, n: int, align: int = 1) -> memoryview:
        """The next ``n`` bytes (a view, no copy)."""
        self._align(align)
        end = self.pos + n
        if end > len(self.buf):
            raise WireError(f"array of {n} bytes runs past the message end ({len(self.buf)} bytes)")
        out = self.buf[self.pos : end]
        self.pos = end
        return out
