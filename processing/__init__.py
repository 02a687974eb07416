"""flightmet's science: ingest, the processing chain, diagnostics and the simulator.

Pure numpy/pandas; imports nothing from ``workers`` or ``service``.
"""

__version__ = "0.2.0"
