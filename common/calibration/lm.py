"""Levenberg–Marquardt for small parameter vectors and many residuals (analytic Jacobians).

Solves min ½‖r(x)‖² with the Marquardt scaling `(JᵀJ + μ diag JᵀJ) δ = −Jᵀ r` (Marquardt 1963);
the normal equations are tiny (≤ 13 unknowns), so each iteration costs one pass over the samples.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Residuals = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class LeastSquaresResult:
    """Solution x, final cost ½‖r‖², iterations, whether the step or cost change converged."""

    x: np.ndarray
    cost: float
    iterations: int
    converged: bool
    jtj: np.ndarray


def levenberg_marquardt(
    fun: Residuals,
    x0: np.ndarray,
    max_iterations: int = 50,
    tolerance: float = 1e-10,
    damping: float = 1e-3,
) -> LeastSquaresResult:
    """Minimise ½‖r(x)‖², `fun(x)` returning (r, J); stops on relative step or cost < tolerance."""
    x = np.asarray(x0, dtype=float).copy()
    r, jac = fun(x)
    cost = 0.5 * float(r @ r)
    mu = damping
    converged = False
    iterations = 0
    jtj = jac.T @ jac
    for iterations in range(1, max_iterations + 1):
        jtj = jac.T @ jac
        gradient = jac.T @ r
        diagonal = np.diag(jtj).copy()
        diagonal[diagonal <= 0] = 1.0
        while True:
            try:
                step = -np.linalg.solve(jtj + mu * np.diag(diagonal), gradient)
            except np.linalg.LinAlgError:
                mu *= 10.0
                if mu > 1e12:
                    return LeastSquaresResult(x, cost, iterations, False, jtj)
                continue
            candidate = x + step
            r_new, jac_new = fun(candidate)
            cost_new = 0.5 * float(r_new @ r_new)
            if np.isfinite(cost_new) and cost_new <= cost:
                break
            mu *= 10.0
            if mu > 1e12:
                return LeastSquaresResult(x, cost, iterations, True, jtj)
        relative_step = np.linalg.norm(step) / (np.linalg.norm(x) + tolerance)
        relative_cost = (cost - cost_new) / max(cost, 1e-300)
        x, r, jac, cost = candidate, r_new, jac_new, cost_new
        mu = max(mu / 10.0, 1e-12)
        if relative_step < tolerance or relative_cost < tolerance:
            converged = True
            break
    return LeastSquaresResult(x, cost, iterations, converged, jac.T @ jac)
