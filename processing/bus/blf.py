"""Vector BLF (binary logging format) read and written as columns.

Layout (as python-can and Vector's tools write it): a 144-byte ``LOGG`` file header with
the start and stop times as Windows SYSTEMTIME, then ``LOBJ`` objects. Top-level objects
are LOG_CONTAINERs (type 10) whose payload is zlib-compressed (method 2) or stored
(method 0); their concatenated payloads are a stream of ``LOBJ`` objects that may cross
container boundaries. Each object has a 16-byte base header (signature, header size,
header version, object size, object type), a version-1 or version-2 header carrying the
timestamp (10 us units when its flags are 1, ns otherwise, relative to the file's start
time) and the object body; objects are padded so that the next one starts within 8 bytes.

The reader decompresses every container, finds object boundaries in one compiled pass
(numba) and gathers identifiers, timestamps and payloads with numpy: no Python call per
frame. It reads CAN_MESSAGE (1), CAN_MESSAGE2 (86), CAN_FD_MESSAGE (100) and
CAN_FD_MESSAGE_64 (101); error frames (73) and other objects are counted, not decoded.
A file cut short (power loss) yields every object that is complete, and says how many
bytes were lost.
"""

from __future__ import annotations

import datetime as dt
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

try:  # ISA-L inflate is a drop-in for zlib's, several times faster
    from isal import isal_zlib
except ImportError:  # pragma: no cover - the dependency is declared; this keeps zlib working
    isal_zlib = None

from processing.errors import BadInput

FILE_HEADER = struct.Struct("<4sLBBBBBBBBQQLL8H8H")
FILE_HEADER_SIZE = 144
OBJ_BASE = struct.Struct("<4sHHLL")
CONTAINER_HEADER = struct.Struct("<H6xL4x")

LOG_CONTAINER = 10
CAN_MESSAGE = 1
CAN_ERROR_EXT = 73
CAN_MESSAGE2 = 86
CAN_FD_MESSAGE = 100
CAN_FD_MESSAGE_64 = 101
CAN_TYPES = (CAN_MESSAGE, CAN_MESSAGE2, CAN_FD_MESSAGE, CAN_FD_MESSAGE_64)

CAN_MSG_EXT = 0x80000000
TIME_TEN_MICS = 1
TIME_ONE_NANS = 2
#: Uncompressed bytes per container, as python-can writes them.
MAX_CONTAINER_BYTES = 128 * 1024

_LOBJ = np.frombuffer(b"LOBJ", dtype=np.uint8)


class BlfError(BadInput):
    """The file is not a BLF file or its structure is broken beyond the good part."""


@dataclass
class BlfFrames:
    """The CAN frames of one BLF file as columns, and what reading it found."""

    timestamp_s: np.ndarray  # float64, logger clock (file start time + object timestamp)
    arbitration_id: np.ndarray  # uint32, identifier without the extended flag
    is_extended: np.ndarray  # bool
    dlc: np.ndarray  # uint8, data length
    payload: np.ndarray  # (N, 8) uint8, zero padded past dlc
    channel: np.ndarray  # uint16 as stored (1-based in BLF)
    start_time_s: float
    notes: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.arbitration_id)


def systemtime_to_unix(st: tuple[int, ...]) -> float:
    """Windows SYSTEMTIME (year, month, weekday, day, h, m, s, ms) to Unix seconds (UTC).

    An all-zero or invalid SYSTEMTIME gives 0.0, as python-can does; object timestamps are
    then relative to the file's start.
    """
    try:
        t = dt.datetime(st[0], st[1], st[3], st[4], st[5], st[6], st[7] * 1000,
                        tzinfo=dt.UTC)
    except ValueError:
        return 0.0
    return t.timestamp()


def unix_to_systemtime(ts: float) -> tuple[int, ...]:
    """Unix seconds to SYSTEMTIME; times before 1990 are written as zeros (python-can's rule)."""
    if ts < 631152000:
        return (0,) * 8
    t = dt.datetime.fromtimestamp(round(ts, 3), tz=dt.UTC)
    return (t.year, t.month, t.isoweekday() % 7, t.day, t.hour, t.minute, t.second,
            t.microsecond // 1000)


def _gather(buf: np.ndarray, offs: np.ndarray, width: int) -> np.ndarray:
    """(N, width) uint8 block of bytes starting at each offset."""
    idx = offs[:, None] + np.arange(width)[None, :]
    return buf[idx]


def _u32(block: np.ndarray, at: int) -> np.ndarray:
    return np.ascontiguousarray(block[:, at:at + 4]).view("<u4").reshape(-1)


def _u64(block: np.ndarray, at: int) -> np.ndarray:
    return np.ascontiguousarray(block[:, at:at + 8]).view("<u8").reshape(-1)


def _inflate(data: bytes) -> bytes:
    """Decompress one container: ISA-L when it can (about 4x zlib), else zlib.

    A container cut short by a truncated file is decompressed as far as it goes by zlib's
    streaming object, which returns what it has instead of failing.
    """
    if isal_zlib is not None:
        try:
            return isal_zlib.decompress(data)
        except isal_zlib.error:
            pass
    return zlib.decompressobj().decompress(data)


def _read_containers(raw: bytes, name: str, notes: dict) -> bytes:
    """Concatenated payloads of the top-level objects, decompressed."""
    parts = []
    pos = _header_size(raw, name)
    n = len(raw)
    containers = 0
    while pos + OBJ_BASE.size <= n:
        sig, hsize, _hver, osize, otype = OBJ_BASE.unpack_from(raw, pos)
        if sig != b"LOBJ":
            nxt = raw.find(b"LOBJ", pos + 1, pos + 9)
            if nxt < 0:
                notes["bytes_unreadable"] = notes.get("bytes_unreadable", 0) + (n - pos)
                notes.setdefault("problems", []).append(
                    f"{name}: no object signature at byte {pos}; rest of file skipped")
                break
            pos = nxt
            continue
        end = pos + osize
        truncated = end > n
        body = raw[pos + hsize:min(end, n)]
        if otype == LOG_CONTAINER:
            containers += 1
            if len(body) < CONTAINER_HEADER.size:
                notes["truncated_bytes"] = notes.get("truncated_bytes", 0) + (n - pos)
                break
            method, usize = CONTAINER_HEADER.unpack_from(body)
            data = body[CONTAINER_HEADER.size:]
            if method == 0:
                parts.append(data)
            elif method == 2:
                try:
                    parts.append(_inflate(data))
                except zlib.error as exc:
                    notes["corrupt_containers"] = notes.get("corrupt_containers", 0) + 1
                    notes.setdefault("problems", []).append(
                        f"{name}: container at byte {pos} does not decompress ({exc})")
            else:
                notes["unknown_compression"] = notes.get("unknown_compression", 0) + 1
        else:
            # Some writers place objects at top level without a container.
            parts.append(raw[pos:min(end, n)])
        if truncated:
            notes["truncated_bytes"] = notes.get("truncated_bytes", 0) + (end - n)
            notes.setdefault("problems", []).append(
                f"{name}: file ends inside the object at byte {pos} "
                f"({end - n} bytes missing); the complete part was read")
            break
        pos = end + (osize % 4)
    notes["containers"] = containers
    return b"".join(parts)


def _header_size(raw: bytes, name: str) -> int:
    """Validate the file header and return its declared size."""
    if len(raw) < FILE_HEADER.size:
        raise BlfError(f"{name}: {len(raw)} bytes is shorter than a BLF file header")
    header = FILE_HEADER.unpack_from(raw)
    if header[0] != b"LOGG":
        raise BlfError(f"{name}: not a BLF file (signature {header[0]!r}, expected b'LOGG')")
    size = header[1]
    if size < FILE_HEADER.size or size > len(raw):
        raise BlfError(f"{name}: BLF header size {size} is invalid")
    return size


def read_blf(path: str | Path, data: bytes | None = None) -> BlfFrames:
    """Read every CAN frame of a BLF file into columns (see module docstring)."""
    name = str(path)
    raw = Path(path).read_bytes() if data is None else data
    if len(raw) == 0:
        raise BlfError(f"{name}: empty file (0 bytes)")
    _header_size(raw, name)
    header = FILE_HEADER.unpack_from(raw)
    start = systemtime_to_unix(header[14:22])
    notes: dict = {"declared_objects": int(header[12])}
    stream = np.frombuffer(_read_containers(raw, name, notes), dtype=np.uint8)
    fixed = _fixed_stride_frames(stream, start, notes)
    if fixed is not None:
        return fixed
    from processing.bus.blf_walk import walk_objects

    offs, types, hsize, osize, skipped, tail = walk_objects(stream)
    if skipped:
        notes["bytes_resynchronised"] = int(skipped)
        notes.setdefault("problems", []).append(
            f"{name}: {skipped} bytes between objects were not BLF objects and were skipped")
    if tail:
        notes["incomplete_tail_bytes"] = int(tail)
    counts = {int(t): int(c) for t, c in zip(*np.unique(types, return_counts=True), strict=True)}
    notes["object_types"] = counts
    notes["error_frames"] = counts.get(CAN_ERROR_EXT, 0)
    return _frames_from_objects(stream, offs, types, hsize, osize, start, notes)


def _fixed_stride_frames(stream: np.ndarray, start: float, notes: dict) -> BlfFrames | None:
    """Frames read through one numpy view when every object is a same-size CAN message.

    Returns None when the stream is anything else (mixed types or sizes, padding, garbage);
    the general walk then reads it.
    """
    if stream.size < 48 or bytes(stream[:4]) != b"LOBJ":
        return None
    hsize, hver = (int(x) for x in stream[4:8].view("<u2"))
    size, otype = (int(x) for x in stream[8:16].view("<u4"))
    if otype not in (CAN_MESSAGE, CAN_MESSAGE2) or size % 4 or size < hsize + 16 or hsize < 32:
        return None
    n = stream.size // size
    tail = stream.size - n * size
    dtype = np.dtype({
        "names": ["sig", "hsize", "hver", "osize", "otype", "flags", "ts", "channel", "dlc",
                  "id", "data"],
        "formats": ["<u4", "<u2", "<u2", "<u4", "<u4", "<u4", "<u8", "<u2", "u1", "<u4",
                    "<u8"],
        "offsets": [0, 4, 6, 8, 12, 16, 24, hsize, hsize + 3, hsize + 4, hsize + 8],
        "itemsize": size,
    })
    rec = np.frombuffer(stream, dtype=dtype, count=n)
    if not ((rec["sig"] == 0x4A424F4C).all() and (rec["osize"] == size).all()
            and (rec["otype"] == otype).all() and (rec["hsize"] == hsize).all()):
        return None
    if tail:
        notes["incomplete_tail_bytes"] = int(tail)
    notes["object_types"] = {otype: int(n)}
    notes["error_frames"] = 0
    factor = np.where(rec["flags"] == TIME_TEN_MICS, 1e-5, 1e-9)
    dlc = np.minimum(rec["dlc"], 8).astype(np.uint8)
    payload = np.ascontiguousarray(rec["data"]).view(np.uint8).reshape(n, 8)
    short = dlc < 8
    if short.any():
        payload[np.arange(8)[None, :] >= dlc[:, None]] = 0
    can_id = rec["id"]
    return BlfFrames(
        timestamp_s=rec["ts"] * factor + start,
        arbitration_id=(can_id & 0x1FFFFFFF).astype(np.uint32),
        is_extended=(can_id & CAN_MSG_EXT) != 0,
        dlc=dlc,
        payload=payload,
        channel=rec["channel"].astype(np.uint16),
        start_time_s=start,
        notes=notes,
    )


def _frames_from_objects(stream, offs, types, hsize, osize, start, notes) -> BlfFrames:
    """Gather the CAN-message objects' fields into columns, in file order."""
    parts = []
    order_keys = []
    for otype in CAN_TYPES:
        sel = np.flatnonzero(types == otype)
        if sel.size == 0:
            continue
        o = offs[sel]
        head = _gather(stream, o, 32)
        flags = _u32(head, 16)
        ts_raw = _u64(head, 24)
        body_off = o + hsize[sel]
        if otype in (CAN_MESSAGE, CAN_MESSAGE2):
            width, id_at, data_at = 16, 4, 8
        elif otype == CAN_FD_MESSAGE:
            width, id_at, data_at = 84, 4, 20
        else:
            width, id_at, data_at = 48, 4, 40
        # Objects shorter than their declared body are dropped, not read past.
        ok = body_off + width <= o + osize[sel]
        if otype == CAN_FD_MESSAGE_64:
            ok = body_off + data_at + 8 <= o + osize[sel]
            width = data_at + 8
        if not ok.all():
            notes["short_objects"] = notes.get("short_objects", 0) + int((~ok).sum())
            sel, o, flags, ts_raw, body_off = sel[ok], o[ok], flags[ok], ts_raw[ok], body_off[ok]
        body = _gather(stream, body_off, width)
        if otype == CAN_FD_MESSAGE_64:
            channel = body[:, 0].astype(np.uint16)
            dlc = body[:, 2]
        elif otype == CAN_FD_MESSAGE:
            channel = np.ascontiguousarray(body[:, 0:2]).view("<u2").reshape(-1)
            dlc = body[:, 14]
        else:
            channel = np.ascontiguousarray(body[:, 0:2]).view("<u2").reshape(-1)
            dlc = body[:, 3]
        can_id = _u32(body, id_at)
        factor = np.where(flags == TIME_TEN_MICS, 1e-5, 1e-9)
        payload = body[:, data_at:data_at + 8].copy()
        dlc = np.minimum(dlc, 8).astype(np.uint8)
        # Bytes past the DLC are not data; python-can drops them, zero them here.
        payload[np.arange(8)[None, :] >= dlc[:, None]] = 0
        parts.append((ts_raw * factor + start, can_id, dlc, payload, channel))
        order_keys.append(o)
    if not parts:
        empty = np.zeros(0)
        return BlfFrames(empty, empty.astype(np.uint32), empty.astype(bool),
                         empty.astype(np.uint8), np.zeros((0, 8), np.uint8),
                         empty.astype(np.uint16), start, notes)
    ts = np.concatenate([p[0] for p in parts])
    can_id = np.concatenate([p[1] for p in parts])
    dlc = np.concatenate([p[2] for p in parts])
    payload = np.concatenate([p[3] for p in parts])
    channel = np.concatenate([p[4] for p in parts])
    if len(parts) > 1:
        order = np.argsort(np.concatenate(order_keys), kind="stable")
        ts, can_id, dlc, payload, channel = (
            ts[order], can_id[order], dlc[order], payload[order], channel[order])
    return BlfFrames(
        timestamp_s=ts,
        arbitration_id=(can_id & 0x1FFFFFFF).astype(np.uint32),
        is_extended=(can_id & CAN_MSG_EXT) != 0,
        dlc=dlc,
        payload=payload,
        channel=channel.astype(np.uint16),
        start_time_s=start,
        notes=notes,
    )


_CAN_OBJ = np.dtype([
    ("sig", "S4"), ("hsize", "<u2"), ("hver", "<u2"), ("osize", "<u4"), ("otype", "<u4"),
    ("flags", "<u4"), ("client", "<u2"), ("over", "<u2"), ("ts", "<u8"),
    ("channel", "<u2"), ("mflags", "u1"), ("dlc", "u1"), ("id", "<u4"), ("data", "u1", (8,)),
])
assert _CAN_OBJ.itemsize == 48


def write_blf(
    path: str | Path,
    timestamp_s: np.ndarray,
    arbitration_id: np.ndarray,
    payload: np.ndarray,
    dlc: np.ndarray | None = None,
    channel: int = 1,
    compression_level: int = 6,
) -> int:
    """Write CAN frames as a BLF file the way python-can's BLFWriter does; returns bytes.

    ``timestamp_s`` are logger-clock seconds (Unix-like); the file's start time is the first
    frame's time truncated to ms, object timestamps are ns after it. Containers hold whole
    objects of at most 128 KiB uncompressed.
    """
    ts = np.asarray(timestamp_s, dtype=float)
    n = ts.size
    payload = np.asarray(payload, dtype=np.uint8).reshape(n, -1)
    start = int(ts[0] * 1000) / 1000 if n else 0.0
    rec = np.zeros(n, dtype=_CAN_OBJ)
    rec["sig"] = b"LOBJ"
    rec["hsize"] = 32
    rec["hver"] = 1
    rec["osize"] = 48
    rec["otype"] = CAN_MESSAGE
    rec["flags"] = TIME_ONE_NANS
    rec["ts"] = np.maximum(np.rint((ts - start) * 1e9), 0).astype(np.uint64)
    rec["channel"] = channel
    rec["dlc"] = payload.shape[1] if dlc is None else np.asarray(dlc, dtype=np.uint8)
    rec["id"] = np.asarray(arbitration_id, dtype=np.uint32)
    rec["data"][:, : payload.shape[1]] = payload[:, :8]
    blob = rec.tobytes()
    per = MAX_CONTAINER_BYTES // _CAN_OBJ.itemsize * _CAN_OBJ.itemsize
    chunks = []
    uncompressed = FILE_HEADER_SIZE
    for i in range(0, len(blob), per):
        part = blob[i:i + per]
        comp = zlib.compress(part, compression_level) if compression_level else part
        method = 2 if compression_level else 0
        osize = OBJ_BASE.size + CONTAINER_HEADER.size + len(comp)
        chunks.append(OBJ_BASE.pack(b"LOBJ", OBJ_BASE.size, 1, osize, LOG_CONTAINER))
        chunks.append(CONTAINER_HEADER.pack(method, len(part)))
        chunks.append(comp)
        chunks.append(b"\x00" * (osize % 4))
        uncompressed += OBJ_BASE.size + CONTAINER_HEADER.size + len(part)
    body = b"".join(chunks)
    filesize = FILE_HEADER_SIZE + len(body)
    stop = float(ts[-1]) if n else 0.0
    header = FILE_HEADER.pack(
        b"LOGG", FILE_HEADER_SIZE, 5, 0, 0, 0, 2, 6, 8, 1,
        filesize, uncompressed, n, 0, *unix_to_systemtime(start), *unix_to_systemtime(stop),
    )
    header += b"\x00" * (FILE_HEADER_SIZE - FILE_HEADER.size)
    Path(path).write_bytes(header + body)
    return filesize
