"""How many examples the property and fuzz tests draw.

The fast loop (``pytest tests/pure tests/bus``) draws few, each property test about a second of
examples, so it stays a loop one runs after every edit; the properties themselves are unchanged.
``HARVEST_FUZZ_EXAMPLES=full`` draws the volumes the issues asked for (e.g. a thousand random
sequences through the orchestrator's chain); ``HARVEST_FUZZ_EXAMPLES=<n>`` draws ``n`` for every
property test (a nightly run, or a bug hunt).
"""

from __future__ import annotations

import os

#: The environment variable that raises (or sets) the example counts.
ENV = "HARVEST_FUZZ_EXAMPLES"


def examples(fast: int, full: int) -> int:
    """The example count for one property test: ``fast`` unless ``HARVEST_FUZZ_EXAMPLES`` says
    ``full`` (then ``full``) or a positive number (then that)."""
    value = os.environ.get(ENV, "").strip().lower()
    if not value:
        return fast
    if value == "full":
        return full
    try:
        n = int(value)
    except ValueError:
        raise ValueError(f"{ENV} must be 'full' or a positive number of examples, not {value!r}") from None
    if n < 1:
        raise ValueError(f"{ENV} must be 'full' or a positive number of examples, not {value!r}")
    return n
