"""Errors the estimators raise; the CLI maps them to exit codes (replay.errors mirrors them)."""
from __future__ import annotations


class EstimationError(Exception):
    """The input cannot be used as given (a missing channel, a bad window): exit code 2."""

    exit_code = 2


class TooLittleData(Exception):
    """Valid input holding too little for the analysis (e.g. < 3 whole periods): exit code 3.

    `partial` carries what could still be estimated (e.g. the current from circling)."""

    exit_code = 3

    def __init__(self, message: str, partial: dict | None = None):
        super().__init__(message)
        self.partial = partial or {}
