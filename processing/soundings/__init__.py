"""Radiosonde soundings: one internal representation, readers for real formats, a writer.

>>> from processing.soundings import read_sounding
>>> [s] = read_sounding("oun_1999050400_TEXTLIST.html")  # doctest: +SKIP
>>> s.levels[["pressure_hpa", "height_m", "temperature_c"]]  # doctest: +SKIP
"""

from .igra import nearest_stations, read_igra2_data, read_igra2_derived, read_igra2_stations
from .model import (
    LEVEL_COLUMNS,
    LEVEL_UNITS,
    Sounding,
    SoundingFormatError,
    SoundingWarning,
    wind_components,
    wind_direction_speed,
)
from .reader import FORMATS, detect_format, read_sounding
from .wyoming import (
    format_wyoming_textlist,
    read_wyoming_textcsv,
    read_wyoming_textlist,
    write_wyoming_textlist,
)

__all__ = [
    "FORMATS",
    "LEVEL_COLUMNS",
    "LEVEL_UNITS",
    "Sounding",
    "SoundingFormatError",
    "SoundingWarning",
    "detect_format",
    "format_wyoming_textlist",
    "nearest_stations",
    "read_igra2_data",
    "read_igra2_derived",
    "read_igra2_stations",
    "read_sounding",
    "read_wyoming_textcsv",
    "read_wyoming_textlist",
    "wind_components",
    "wind_direction_speed",
    "write_wyoming_textlist",
]
