"""Readers for other facilities' processed air-data files (tables in SI units).

These exercise the parts of the chain that do not depend on the AIMMS-20 bus (air data,
wind, temperature) against peer results on real measurements.
"""
