"""Maximum-likelihood refinement of hard and soft iron: min Σ (‖G (mᵢ − b)‖ − B)².

With isotropic Gaussian noise on the corrected field the radial residual is the likelihood's
leading term, so this refines the algebraic fit towards the geometric (maximum-likelihood)
solution. G is symmetric (6 unknowns), b has 3; the Jacobian is analytic: with yᵢ = G eᵢ,
eᵢ = mᵢ − b, uᵢ = yᵢ/‖yᵢ‖: ∂rᵢ/∂G_jk = u_j e_k (+ u_k e_j for j ≠ k), ∂rᵢ/∂b = −G uᵢ.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.calibration.lm import levenberg_marquardt

UPPER = ((0, 0), (1, 1), (2, 2), (1, 2), (0, 2), (0, 1))


def symmetric_from_vector(theta: np.ndarray) -> np.ndarray:
    """3×3 symmetric matrix from [G00, G11, G22, G12, G02, G01]."""
    g = np.empty((3, 3))
    for value, (j, k) in zip(theta, UPPER, strict=True):
        g[j, k] = g[k, j] = value
    return g


def vector_from_symmetric(g: np.ndarray) -> np.ndarray:
    """[G00, G11, G22, G12, G02, G01] of a 3×3 matrix (its symmetric part)."""
    s = 0.5 * (g + g.T)
    return np.array([s[j, k] for j, k in UPPER])


@dataclass(frozen=True)
class Refinement:
    """Refined hard iron (samples' units), symmetric soft iron, RMS radial residual, iterations."""

    hard_iron: np.ndarray
    soft_iron: np.ndarray
    residual_rms: float
    iterations: int
    converged: bool


def radial_residuals(
    params: np.ndarray, samples: np.ndarray, field: float
) -> tuple[np.ndarray, np.ndarray]:
    """r = ‖G (m − b)‖ − B and its (n, 9) Jacobian for params [G (6), b (3)]."""
    g = symmetric_from_vector(params[:6])
    e = samples - params[6:]
    y = e @ g
    norm = np.sqrt(np.einsum("ij,ij->i", y, y))
    u = y / norm[:, None]
    jac = np.empty((len(samples), 9))
    for column, (j, k) in enumerate(UPPER):
        jac[:, column] = u[:, j] * e[:, k] if j == k else u[:, j] * e[:, k] + u[:, k] * e[:, j]
    jac[:, 6:] = -(u @ g)
    return norm - field, jac


def refine_maximum_likelihood(
    samples: np.ndarray,
    field: float,
    hard_iron: np.ndarray,
    soft_iron: np.ndarray,
    max_iterations: int = 50,
) -> Refinement:
    """Gauss–Newton/LM from an algebraic start (hard_iron, soft_iron) to min Σ(‖G(m − b)‖ − B)²."""
    samples = np.asarray(samples, dtype=float)
    x0 = np.concatenate((vector_from_symmetric(soft_iron), np.asarray(hard_iron, dtype=float)))
    result = levenberg_marquardt(
        lambda p: radial_residuals(p, samples, field), x0, max_iterations=max_iterations
    )
    g = symmetric_from_vector(result.x[:6])
    r, _ = radial_residuals(result.x, samples, field)
    return Refinement(
        hard_iron=result.x[6:].copy(),
        soft_iron=g,
        residual_rms=float(np.sqrt(np.mean(r * r))),
        iterations=result.iterations,
        converged=result.converged,
    )
