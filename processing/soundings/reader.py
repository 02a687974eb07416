"""Read any supported sounding file, choosing the reader from the content (not the name).

Recognised: Wyoming TEXT:LIST page (HTML with ``<PRE>`` table and station block, or the same
page saved or copied as text) or bare table, Wyoming TEXT:CSV (also inside an HTML page),
IGRA v2 sounding data and IGRA v2 derived parameters; any of these gzip-compressed
(``.gz``) or in a ``.zip`` archive (every member read). Anything else is refused with what
the file looks like: an HTML page and its text (Wyoming's ``Can't get ...`` answer), a CSV
and its columns, the IGRA v2 station list (read with
:func:`~processing.soundings.igra.read_igra2_stations`), a compressed file and what it holds.
"""

from __future__ import annotations

import gzip
import html
import io
import os
import re
import zipfile
import zlib
from pathlib import Path

from . import igra, wyoming
from .model import Sounding, SoundingFormatError, read_text_source, text_lines

_PARSERS = {
    wyoming.FORMAT_TEXTLIST: wyoming.parse_wyoming_textlist,
    wyoming.FORMAT_TEXTLIST_TABLE: wyoming.parse_wyoming_textlist,
    wyoming.FORMAT_TEXTCSV: wyoming.parse_wyoming_textcsv,
    igra.FORMAT_DATA: igra.parse_igra2_data,
    igra.FORMAT_DERIVED: igra.parse_igra2_derived,
}
FORMATS: tuple[str, ...] = tuple(_PARSERS)
SUPPORTED = ("supported: a Wyoming TEXT:LIST page (HTML or saved as text) or bare table, "
             "Wyoming TEXT:CSV, an IGRA v2 sounding-data or derived-parameter file, or any of "
             "them as .gz or .zip")
_GZIP_MAGIC = b"\x1f\x8b"
_ZIP_MAGIC = b"PK\x03\x04"
_TAG_RE = re.compile(r"<[^>]*>")
_PRE_RE = re.compile(r"<PRE>(.*?)</PRE>", re.IGNORECASE | re.DOTALL)
#: decompressed size allowed for one member (a radiosonde station's whole IGRA history is
#: below 200 MB; more is refused rather than filling memory)
MAX_DECOMPRESSED_BYTES = 512 * 1024**2


def detect_format(text: str) -> str | None:
    """The format name of sounding ``text`` (one of :data:`FORMATS`), or None if unknown."""
    kind = igra.looks_like_igra2(text)
    if kind:
        return kind
    if wyoming.looks_like_textcsv(text):
        return wyoming.FORMAT_TEXTCSV
    if wyoming.looks_like_textlist(text):
        html_page = "<pre>" in text.lower()
        return wyoming.FORMAT_TEXTLIST if html_page else wyoming.FORMAT_TEXTLIST_TABLE
    return None


def read_sounding(path_or_bytes, name: str | None = None) -> list[Sounding]:
    """All soundings in a file: a path (str/PathLike), bytes, or a binary/text stream.

    ``name`` labels the source in errors and in ``Sounding.source_name`` (default: the path;
    ``archive.zip:member`` for a zip member). Raises :class:`SoundingFormatError` naming the
    source, the line where one applies, what the file looks like and what is supported.
    """
    data, label = _source_bytes(path_or_bytes, name)
    if data.startswith(_GZIP_MAGIC):
        return _read_text(_gunzip(data, label), label, "gzip-compressed file")
    if data.startswith(_ZIP_MAGIC):
        return _read_zip(data, label)
    return _read_text(data, label, None)


def _source_bytes(source, name) -> tuple[bytes, str]:
    """The raw bytes of a path, bytes or stream, and its label (text streams are encoded)."""
    if isinstance(source, bytes | bytearray | memoryview):
        return bytes(source), name or "<bytes>"
    if isinstance(source, str | os.PathLike):
        return Path(source).read_bytes(), name or str(source)
    if hasattr(source, "read"):
        data = source.read()
        label = name or str(getattr(source, "name", "<stream>"))
        return (data.encode("utf-8") if isinstance(data, str) else bytes(data)), label
    raise TypeError(f"cannot read a sounding from {type(source).__name__}")


def _gunzip(data: bytes, label: str) -> bytes:
    """The content of a gzip stream, bounded by :data:`MAX_DECOMPRESSED_BYTES`."""
    try:
        with gzip.GzipFile(fileobj=io.BytesIO(data)) as f:
            out = f.read(MAX_DECOMPRESSED_BYTES + 1)
    except (OSError, EOFError, zlib.error) as exc:
        raise SoundingFormatError(label, None, f"a damaged gzip-compressed file ({exc})") \
            from None
    if len(out) > MAX_DECOMPRESSED_BYTES:
        raise SoundingFormatError(label, None, "a gzip-compressed file of more than "
                                  f"{MAX_DECOMPRESSED_BYTES // 1024**2} MiB")
    return out


def _read_zip(data: bytes, label: str) -> list[Sounding]:
    """Every member of a zip archive that is a sounding; any other member is an error."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        members = [m for m in archive.infolist() if not m.is_dir()]
    except zipfile.BadZipFile as exc:
        raise SoundingFormatError(label, None, f"a damaged zip archive ({exc})") from None
    if not members:
        raise SoundingFormatError(label, None, f"an empty zip archive; {SUPPORTED}")
    out = []
    for m in members:
        if m.file_size > MAX_DECOMPRESSED_BYTES:
            raise SoundingFormatError(f"{label}:{m.filename}", None, "a zip member of "
                                      f"{m.file_size} bytes, more than allowed")
        with archive.open(m) as f:
            content = f.read()
        if content.startswith(_GZIP_MAGIC):
            content = _gunzip(content, f"{label}:{m.filename}")
        out.extend(_read_text(content, f"{label}:{m.filename}", "zip archive member"))
    return out


def _read_text(data: bytes, label: str, container: str | None) -> list[Sounding]:
    """Decode and parse one text source; refuse with a description of what it is."""
    text, _ = read_text_source(data, label)
    if not text.strip():
        raise SoundingFormatError(label, None, _within(container, "empty file, no sounding "
                                                                  "in it"))
    kind = detect_format(text)
    if kind is None:
        inner = _html_csv(text)
        if inner is not None:
            return wyoming.parse_wyoming_textcsv(inner, label)
        raise SoundingFormatError(label, None, "unrecognised sounding format: " +
                                  _within(container, describe(text, data)) + f"; {SUPPORTED}")
    return _PARSERS[kind](text, label)


def _within(container: str | None, what: str) -> str:
    return what if container is None else f"{container} holding {what}"


def _html_csv(text: str) -> str | None:
    """The TEXT:CSV inside an HTML page's ``<PRE>`` block, if that is what the page holds."""
    if "<" not in text:
        return None
    for block in _PRE_RE.findall(text):
        inner = html.unescape(block).strip("\r\n")
        if wyoming.looks_like_textcsv(inner):
            return inner
    return None


def describe(text: str, data: bytes | None = None) -> str:
    """What an unrecognised file looks like, in a few words a user can act on."""
    if data is not None and b"\x00" in data[:4096]:
        return f"binary data (first bytes {data[:8].hex(' ')}), not a text sounding"
    if igra.looks_like_igra2_stations(text):
        n = sum(1 for ln in text_lines(text) if ln.strip())
        return (f"an IGRA v2 station list ({n} station{'s' if n != 1 else ''}), not a "
                "sounding: read it with "
                "read_igra2_stations")
    lower = text.lstrip()[:2000].lower()
    if lower.startswith(("<html", "<!doctype", "<?xml")) or "<body" in lower:
        words = " ".join(html.unescape(_TAG_RE.sub(" ", text)).split())
        title = re.search(r"<title>(.*?)</title>", text, re.IGNORECASE | re.DOTALL)
        head = f" titled {title.group(1).strip()!r}" if title else ""
        return f"an HTML page{head} without a sounding table; its text: {words[:300]!r}"
    first = next((ln for ln in text_lines(text) if ln.strip()), "")
    if first.count(",") >= 2:
        cols = [c.strip() for c in first.split(",")]
        return (f"a CSV file with columns {', '.join(cols[:20])}"
                + (" ..." if len(cols) > 20 else "")
                + " (TEXT:CSV needs a pressure_<unit> column)")
    return f"text starting {first.strip()[:120]!r}, not a known sounding layout"
