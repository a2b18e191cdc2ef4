"""The one error family the CLI turns into a one-line message and an exit code."""
from __future__ import annotations


class AuvReplayError(Exception):
    """Base of every error the user can act on. exit_code follows DESIGN.md section 6."""

    exit_code = 1


class BadInputError(AuvReplayError):
    """Usage or bad input: the message names the problem and the fix."""

    exit_code = 2


class InsufficientDataError(AuvReplayError):
    """Valid input that holds too little for the analysis."""

    exit_code = 3
