"""Canonical JSON: sorted keys, shortest-repr floats, no NaN, so the same content always gives
the same bytes (entry ids, meta.json, provenance attributes)."""

from __future__ import annotations

import datetime as _dt
import json
import os
from typing import Any

__all__ = ["canonical_json"]


# --------------------------------------------------------------------------- canonical JSON
def _json_default(obj: Any) -> Any:
    # Lazy numpy handling so this module does not need numpy to import.
    mod = type(obj).__module__
    if mod == "numpy":
        import numpy as np

        if isinstance(obj, np.ndarray):
            return obj.tolist()
        if isinstance(obj, np.bool_):
            return bool(obj)
        if isinstance(obj, np.integer):
            return int(obj)
        if isinstance(obj, np.floating):
            return float(obj)
        if isinstance(obj, np.str_):
            return str(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (_dt.datetime, _dt.date)):
        return obj.isoformat()
    raise TypeError(
        f"cannot serialize {type(obj).__name__} {obj!r} to canonical JSON; "
        "use str, int, float, bool, None, lists and dicts with str keys"
    )


def canonical_json(obj: Any, *, indent: int | None = None) -> str:
    """Deterministic JSON: sorted keys, no whitespace (unless ``indent``), shortest-repr floats.

    Floats use Python's repr (``0.1`` -> ``0.1``, round-trip exact); tuples become lists; numpy
    scalars and arrays become their Python equivalents; NaN and infinity are refused.
    """
    try:
        if indent is None:
            return json.dumps(
                obj,
                sort_keys=True,
                separators=(",", ":"),
                ensure_ascii=False,
                allow_nan=False,
                default=_json_default,
            )
        return json.dumps(
            obj,
            sort_keys=True,
            indent=indent,
            ensure_ascii=False,
            allow_nan=False,
            default=_json_default,
        )
    except ValueError as e:
        raise ValueError(
            f"cannot write canonical JSON: {e} (NaN/inf are not allowed; use null or a string)"
        ) from None
