"""Strict JSON for everything a run writes (summary, node results, proxy statistics).

JSON has no NaN or Infinity; Python's ``json`` writes them as bare words that strict readers
(JavaScript's ``JSON.parse``, ``jq``, most other languages) reject. A non-finite float — a
region never reached, a percentile of no samples — is written as ``null`` instead.
"""

from __future__ import annotations

import json
import math
from typing import Any


def finite_or_none(obj: Any) -> Any:
    """``obj`` with every non-finite float (at any depth of dicts, lists, tuples) as None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [finite_or_none(v) for v in obj]
    return obj


def dumps(obj: Any, **kwargs) -> str:
    """Strict JSON text of ``obj`` (non-finite floats as ``null``); ``kwargs`` as json.dumps."""
    return json.dumps(finite_or_none(obj), allow_nan=False, **kwargs)
