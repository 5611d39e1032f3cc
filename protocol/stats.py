"""The one percentile definition of the project: every p50/p99 on the wire, in a log line or a bench.

Nearest rank (numpy's ``method="inverted_cdf"``): the smallest sample with at least a fraction ``q``
of the samples at or below it. It is always a value that was measured, never an interpolation
between two, and the p99 of 100 samples is the 99th smallest.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

from protocol.errors import ProtocolError


def percentile(values: Iterable[float], q: float) -> float:
    """The ``q`` quantile (0..1) of ``values`` by nearest rank.

    Raises:
        ProtocolError: If there are no values or ``q`` is outside 0..1.
    """
    v = sorted(values)
    if not v:
        raise ProtocolError("percentile of no values")
    if not 0.0 <= q <= 1.0:
        raise ProtocolError(f"percentile q {q} outside 0..1")
    return v[max(0, math.ceil(q * len(v)) - 1)]
