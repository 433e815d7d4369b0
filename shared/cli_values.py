"""Command-line values that several commands share: the sample-source flags and JSON-safe output.

Kept free of Zenoh and Rerun imports so that ``etpo simulate`` (no network) can use it as well
as the services.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

__all__ = ["SOURCE_FLAGS", "json_safe", "source_options"]

#: Flags of ``etpo simulate`` and ``etpo sensor`` passed unchanged to
#: :class:`~etpo.shared.sensor_core.SampleSource`: the argparse ``dest`` equals the keyword.
SOURCE_FLAGS = ("policy", "period", "deadband", "monitor", "h", "plant")


def source_options(args: argparse.Namespace) -> dict[str, Any]:
    """The :data:`SOURCE_FLAGS` of ``args`` as keyword arguments of :class:`~etpo.shared.sensor_core.SampleSource`."""
    return {name: getattr(args, name) for name in SOURCE_FLAGS}


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, +-inf) replaced by ``None``, since JSON has neither.

    Dicts and lists are copied recursively (tuples become lists, as JSON writes them); every
    other value is returned as it is.
    """
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
