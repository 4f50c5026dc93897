"""The server: plugin host, per-asset pipelines, replay, ingest, state store and metrics."""
