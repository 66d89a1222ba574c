"""The mathematics of icnn-mpc: no network, no clock, no global state.

Nothing in this package imports `service`, FastAPI, paho-mqtt, APScheduler or sqlite3.
"""
