"""Writing a simulated run as a log file; the format follows the output file's extension."""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from .errors import BadInputError
from .io_util import atomic_path

CANONICAL_SIM_COLUMNS = ["t", "x", "y", "psi", "u", "v", "r", "a_p", "a_s"]


def write_simulation(traj: pd.DataFrame, output: str | Path) -> Path:
    """Write `traj` to `output` atomically; .csv holds the canonical columns (SI, NED, radians)."""
    path = Path(output)
    suffix = path.suffix.lower()
    if suffix != ".csv":
        raise BadInputError(f"-o {path}: unknown output format {suffix or '(none)'}; use .csv")
    if not path.parent.exists():
        raise BadInputError(f"-o {path}: folder {path.parent} does not exist")
    with atomic_path(path) as tmp:
        traj[CANONICAL_SIM_COLUMNS].to_csv(tmp, index=False, float_format="%.9g")
    return path
