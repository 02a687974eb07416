"""Vectorised CAN codec built from the bus's DBC file.

The DBC (``reference_j4100.dbc`` for the reference installation, or any other aircraft's
file) is parsed once with cantools; each message becomes a list of bit-field specs. Frames
of one identifier are decoded together: the 8 payload bytes are viewed as one little-endian
uint64 per frame and every signal is a shift, a mask, a sign extension and a scale, over the
whole column at once. Encoding is the inverse with rounding and saturation.

Only Intel (little-endian) signals are supported, which is all the AIMMS-20 bus uses; a DBC
with Motorola signals is refused with an error naming the signal.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import cantools
import numpy as np

from processing.errors import BadInput


class DbcError(BadInput):
    """The DBC file cannot serve as a bus description for this reader."""


@dataclass(frozen=True)
class SignalSpec:
    """One bit field of a message: where it sits and how raw maps to physical."""

    name: str
    start_bit: int
    length: int
    signed: bool
    scale: float
    offset: float
    unit: str

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length - 1)) - 1 if self.signed else (1 << self.length) - 1


@dataclass(frozen=True)
class MessageSpec:
    """A CAN message of the bus: identifier, name, payload length and signals."""

    frame_id: int
    name: str
    length: int
    signals: tuple[SignalSpec, ...]

    def signal(self, name: str) -> SignalSpec:
        for s in self.signals:
            if s.name == name:
                return s
        raise KeyError(f"{self.name} has no signal {name!r}")


@dataclass(frozen=True)
class BusSpec:
    """The whole bus: messages by identifier and by name."""

    path: str
    by_id: dict[int, MessageSpec]
    by_name: dict[str, MessageSpec]

    def __hash__(self) -> int:
        return hash(self.path)


DEFAULT_DBC = "reference_j4100.dbc"


def default_dbc_path() -> Path:
    """Path of the reference installation's DBC shipped with the package."""
    return Path(str(resources.files("processing.bus").joinpath(DEFAULT_DBC)))


@lru_cache(maxsize=8)
def load_bus(path: str | None = None) -> BusSpec:
    """Parse a DBC file (default: the reference installation's) into a BusSpec."""
    path = str(path or default_dbc_path())
    try:
        db = cantools.database.load_file(path, strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        raise DbcError(f"{path}: cannot load DBC: {exc}") from exc
    messages = []
    for m in db.messages:
        if m.is_extended_frame:
            raise DbcError(f"{path}: message {m.name} uses a 29-bit identifier; the bus is 2.0A")
        sigs = []
        for s in m.signals:
            if s.byte_order != "little_endian":
                raise DbcError(f"{path}: signal {m.name}.{s.name} is big-endian (unsupported)")
            if s.start + s.length > 64:
                raise DbcError(f"{path}: signal {m.name}.{s.name} runs past 8 bytes")
            sigs.append(
                SignalSpec(
                    s.name, s.start, s.length, s.is_signed, float(s.scale), float(s.offset),
                    s.unit or "",
                )
            )
        messages.append(MessageSpec(m.frame_id, m.name, m.length, tuple(sigs)))
    by_id = {m.frame_id: m for m in messages}
    return BusSpec(path, by_id, {m.name: m for m in messages})


def payload_words(payloads: np.ndarray) -> np.ndarray:
    """(N, 8) uint8 payloads as N little-endian uint64 words."""
    p = np.ascontiguousarray(payloads, dtype=np.uint8)
    return p.view("<u8").reshape(-1)


def decode_raw(words: np.ndarray, sig: SignalSpec) -> np.ndarray:
    """Raw integer values of one signal from uint64 payload words (int64 result)."""
    mask = np.uint64((1 << sig.length) - 1)
    raw = ((words >> np.uint64(sig.start_bit)) & mask).astype(np.int64)
    if sig.signed:
        half = 1 << (sig.length - 1)
        raw = np.where(raw >= half, raw - (1 << sig.length), raw)
    return raw


def decode_message(msg: MessageSpec, payloads: np.ndarray) -> dict[str, np.ndarray]:
    """Physical values of every signal of ``msg`` for payloads of shape (N, 8)."""
    return decode_words(msg, payload_words(payloads))


def decode_words(msg: MessageSpec, words: np.ndarray) -> dict[str, np.ndarray]:
    """Physical values of every signal of ``msg`` for little-endian uint64 payload words."""
    out = {}
    for sig in msg.signals:
        raw = decode_raw(words, sig)
        if sig.scale == 1.0 and sig.offset == 0.0:
            out[sig.name] = raw
        else:
            out[sig.name] = raw * sig.scale + sig.offset
    return out


def encode_message(
    msg: MessageSpec, values: dict[str, np.ndarray], n: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Payloads (N, 8) uint8 from physical values, and a per-frame saturation flag.

    Missing signals encode as raw 0. Values are rounded to the nearest raw step; values
    beyond a field's range are clipped and flagged (the sensor's "saturated" status bit).
    """
    if n is None:
        n = len(next(iter(values.values())))
    words = np.zeros(n, dtype=np.uint64)
    saturated = np.zeros(n, dtype=bool)
    for sig in msg.signals:
        if sig.name not in values:
            continue
        phys = np.asarray(values[sig.name], dtype=float)
        raw = np.rint((phys - sig.offset) / sig.scale)
        bad = ~np.isfinite(raw)
        raw = np.where(bad, 0.0, raw)
        over = (raw < sig.raw_min) | (raw > sig.raw_max)
        saturated |= over
        raw = np.clip(raw, sig.raw_min, sig.raw_max).astype(np.int64)
        mask = (1 << sig.length) - 1
        words |= (raw & mask).astype(np.uint64) << np.uint64(sig.start_bit)
    payload = words.astype("<u8").view(np.uint8).reshape(n, 8)
    return payload[:, : msg.length].copy() if msg.length < 8 else payload, saturated
