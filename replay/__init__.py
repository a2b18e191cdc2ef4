"""auv-replay's outer layer: log ingest and writing, the replay pipeline, rendering and the CLI.

The only package that reads or writes files; numerical methods live in `sim` and `estimators`.
"""
__version__ = "0.1.0"
