"""Read any supported sounding file, choosing the reader from the content (not the name).

Recognised: Wyoming TEXT:LIST page (HTML with ``<PRE>`` table and station block) or bare
table, Wyoming TEXT:CSV, IGRA v2 sounding data and IGRA v2 derived parameters.
"""

from __future__ import annotations

from . import igra, wyoming
from .model import Sounding, SoundingFormatError, read_text_source

_PARSERS = {
    wyoming.FORMAT_TEXTLIST: wyoming.parse_wyoming_textlist,
    wyoming.FORMAT_TEXTLIST_TABLE: wyoming.parse_wyoming_textlist,
    wyoming.FORMAT_TEXTCSV: wyoming.parse_wyoming_textcsv,
    igra.FORMAT_DATA: igra.parse_igra2_data,
    igra.FORMAT_DERIVED: igra.parse_igra2_derived,
}
FORMATS: tuple[str, ...] = tuple(_PARSERS)


def detect_format(text: str) -> str | None:
    """The format name of sounding ``text`` (one of :data:`FORMATS`), or None if unknown."""
    kind = igra.looks_like_igra2(text)
    if kind:
        return kind
    if wyoming.looks_like_textcsv(text):
        return wyoming.FORMAT_TEXTCSV
    if wyoming.looks_like_textlist(text):
        html = "<pre>" in text.lower()
        return wyoming.FORMAT_TEXTLIST if html else wyoming.FORMAT_TEXTLIST_TABLE
    return None


def read_sounding(path_or_bytes, name: str | None = None) -> list[Sounding]:
    """All soundings in a file: a path (str/PathLike), bytes, or a binary/text stream.

    ``name`` labels the source in errors and in ``Sounding.source_name`` (default: the path).
    Raises :class:`SoundingFormatError` naming the source, and the line where one applies.
    """
    text, label = read_text_source(path_or_bytes, name)
    if not text.strip():
        raise SoundingFormatError(label, None, "empty file, no sounding in it")
    kind = detect_format(text)
    if kind is None:
        raise SoundingFormatError(
            label, None, "unrecognised sounding format (expected a Wyoming TEXT:LIST page or "
            "table, Wyoming TEXT:CSV, or an IGRA v2 data or derived-parameter file)"
        )
    return _PARSERS[kind](text, label)
