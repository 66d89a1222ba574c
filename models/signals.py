"""The names of the measured signals: the columns of the measurement table and the MQTT sensors.

``room_temperature``, ``neighbor_temperature``, ``ambient_temperature`` (C), ``solar_irradiance``
(W/m2, global horizontal), ``heat_energy`` (kWh delivered by the panels over the interval,
negative when cooling).
"""

from __future__ import annotations

TIMESTAMP = "timestamp"
SENSOR_NAMES: tuple[str, ...] = (
    "room_temperature",
    "neighbor_temperature",
    "ambient_temperature",
    "solar_irradiance",
    "heat_energy",
)
#: the header of a measurement table
TABLE_COLUMNS: tuple[str, ...] = (TIMESTAMP, *SENSOR_NAMES)
