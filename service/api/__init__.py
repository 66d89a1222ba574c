"""The REST API (FastAPI): status, override, history, metrics, readiness; OpenAPI at ``/docs``."""
