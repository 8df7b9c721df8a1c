"""What the checks of controller/'s closed forms against scipy share: the rates, the relative error."""
from __future__ import annotations

import numpy as np

# Rates 1..1000 Hz, the config's range, with uneven ones between the round ones.
CF_RATES_HZ = (1.0, 2.0, 3.3, 5.0, 10.0, 21.0, 39.0, 50.0, 100.0, 200.0, 400.0, 500.0, 777.0, 1000.0)


def rel_err(a, b) -> float:
    """The largest relative error of a against the reference b, element by element (0 for empty)."""
    a, b = np.asarray(a, dtype=complex), np.asarray(b, dtype=complex)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300))) if a.size else 0.0
