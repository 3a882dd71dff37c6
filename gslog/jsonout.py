"""JSON for the commands' --json output: numpy scalars become plain numbers, inf/nan become null."""
from __future__ import annotations

import json
import math

import numpy as np


def plain(o):
    """``o`` with numpy scalars turned into Python numbers and non-finite floats into None."""
    if isinstance(o, dict):
        return {str(k): plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [plain(v) for v in o]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def dumps(o) -> str:
    return json.dumps(plain(o), indent=2)
