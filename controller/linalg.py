"""Small dense linear algebra the discretisation needs (numpy only, used at set-up time)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


def balance(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Diagonal similarity (Parlett-Reinsch): returns (D^-1 A D, d) with comparable row and
    column norms. The ESO's matrices span twelve decades (alpha4/eps^4 = 1e12) and lose digits in
    scaling and squaring without it."""
    b = np.array(a, dtype=float)
    d = np.ones(b.shape[0])
    for _ in range(50):
        converged = True
        for i in range(b.shape[0]):
            c = float(np.sum(np.abs(b[:, i])) - abs(b[i, i]))
            r = float(np.sum(np.abs(b[i, :])) - abs(b[i, i]))
            if c == 0.0 or r == 0.0:
                continue
            g = math.sqrt(r / c)
            if abs(g - 1.0) > 1e-3:
                converged = False
                b[:, i] *= g
                b[i, :] /= g
                d[i] *= g
        if converged:
            break
    return b, d


def expm(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Matrix exponential: balancing, then scaling and squaring of a degree-18 Taylor polynomial.

    Only used once per controller set-up, on small matrices.
    """
    b, d = balance(np.asarray(a, dtype=float))
    return (d[:, None] * _expm_taylor(b)) / d[None, :]


def _expm_taylor(a: NDArray[np.float64]) -> NDArray[np.float64]:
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
