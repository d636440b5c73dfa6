"""Small dense linear algebra the discretisation needs (numpy only, used at set-up time)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def expm(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Matrix exponential by scaling and squaring of a degree-18 Taylor polynomial.

    Accurate to a few ulps relative for the small, well-scaled matrices used here
    (||A T|| is scaled below 0.5 before the series). Only used once per controller set-up.
    """
    a = np.asarray(a, dtype=float)
    norm = float(np.linalg.norm(a, ord=1))
    squarings = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    scaled = a / (2.0**squarings)
    result = np.eye(a.shape[0])
    term = np.eye(a.shape[0])
    for k in range(1, 19):
        term = term @ scaled / k
        result = result + term
    for _ in range(squarings):
        result = result @ result
    return result


def spectral_radius(a: NDArray[np.float64]) -> float:
    """Largest eigenvalue modulus."""
    return float(np.max(np.abs(np.linalg.eigvals(a))))
