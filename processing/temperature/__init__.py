"""Temperature: dynamic heating, thermistor + housing lag (Eqs. 59-69), its calibration
(Eqs. 70-78) and the chain stage that writes ``temperature.parquet``.

>>> from processing.temperature import LagParameters, deconvolve, temperature_stage
"""

from .calibration import (
    CalibrationFit,
    CalibrationSegment,
    calibration_residuals,
    find_calibration_segments,
    fit_housing_lag,
    ideal_temperature,
)
from .lag import (
    LagParameters,
    deconvolve,
    deconvolve_fft,
    deconvolve_series,
    forward_response,
    inverse_transfer_function,
    noise_gain,
    ramp_response,
    step_response,
    transfer_function,
)
from .product import (
    QC_BAD,
    QC_BITS,
    TemperatureOptions,
    TemperatureResult,
    build_temperature_product,
    temperature_stage,
)

__all__ = [
    "QC_BAD",
    "QC_BITS",
    "CalibrationFit",
    "CalibrationSegment",
    "LagParameters",
    "TemperatureOptions",
    "TemperatureResult",
    "build_temperature_product",
    "calibration_residuals",
    "deconvolve",
    "deconvolve_fft",
    "deconvolve_series",
    "find_calibration_segments",
    "fit_housing_lag",
    "forward_response",
    "ideal_temperature",
    "inverse_transfer_function",
    "noise_gain",
    "ramp_response",
    "step_response",
    "temperature_stage",
    "transfer_function",
]
