"""Ellipsoid-specific least-squares fit of a quadric (Li & Griffiths 2004, as used by Cui et al.).

The quadric is `a x² + b y² + c z² + 2f yz + 2g xz + 2h xy + 2p x + 2q y + 2r z + d = 0` with
coefficient vector `N = [a, b, c, f, g, h, p, q, r, d]`. The fit minimises the algebraic distance
`‖D N‖²` subject to `k J − I² = 1`, `I = a + b + c`, `J = ab + bc + ca − f² − g² − h²`, which is the
generalised eigenproblem `Dᵀ D N = λ C N`; the fit is the eigenvector of its single positive
eigenvalue, and `λ = ‖D N‖²` is the algebraic distance.

Numerics: the samples are centred and scaled before the design matrix is formed (an exact change of
variables: the quadratic part A and hence the constraint are unchanged, the distance scales by s⁴),
and the 10×10 problem is reduced to 6×6 by eliminating the linear part (Li & Griffiths eq. 15–17):
`(S₁₁ − S₁₂ S₂₂⁻¹ S₂₁) v₁ = λ C₁ v₁`, `v₂ = −S₂₂⁻¹ S₂₁ v₁`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

K_PAPER = 4.0
K_MAX = 1.0e4


@dataclass(frozen=True)
class Quadric:
    """Fitted quadric `xᵀ A x + 2 uᵀ x + d = 0` in the samples' own units.

    `coefficients` is N = [a, b, c, f, g, h, p, q, r, d] normalised to `k J − I² = 1`;
    `algebraic_distance` is ‖D N‖² over the fitted samples; `k` the constraint parameter used.
    """

    coefficients: np.ndarray
    algebraic_distance: float
    k: float
    sample_count: int

    @property
    def quadratic(self) -> np.ndarray:
        """A = [[a, h, g], [h, b, f], [g, f, c]]."""
        a, b, c, f, g, h = self.coefficients[:6]
        return np.array([[a, h, g], [h, b, f], [g, f, c]])

    @property
    def linear(self) -> np.ndarray:
        """[p, q, r]."""
        return self.coefficients[6:9].copy()

    @property
    def constant(self) -> float:
        """d."""
        return float(self.coefficients[9])

    def is_ellipsoid(self) -> bool:
        """True when A is definite and the surface is real (a non-degenerate real ellipsoid)."""
        return ellipsoid_check(self.coefficients)


def design_matrix(samples: np.ndarray) -> np.ndarray:
    """Rows [x², y², z², 2yz, 2xz, 2xy, 2x, 2y, 2z, 1] of the (n, 3) samples."""
    samples = np.asarray(samples, dtype=float)
    x, y, z = samples[:, 0], samples[:, 1], samples[:, 2]
    d = np.empty((len(samples), 10))
    np.multiply(samples, samples, out=d[:, 0:3])
    np.multiply(y, z, out=d[:, 3])
    np.multiply(x, z, out=d[:, 4])
    np.multiply(x, y, out=d[:, 5])
    d[:, 3:6] *= 2.0
    np.multiply(samples, 2.0, out=d[:, 6:9])
    d[:, 9] = 1.0
    return d


def constraint_matrix(k: float = K_PAPER) -> np.ndarray:
    """C₁ (6×6) with v₁ᵀ C₁ v₁ = k J − I² for v₁ = [a, b, c, f, g, h] (Li & Griffiths eq. 8)."""
    c1 = np.zeros((6, 6))
    c1[:3, :3] = k / 2.0 - 1.0
    np.fill_diagonal(c1[:3, :3], -1.0)
    c1[3:, 3:] = -k * np.eye(3)
    return c1


def constraint_value(coefficients: np.ndarray, k: float = K_PAPER) -> float:
    """k J − I² of a coefficient vector."""
    v1 = coefficients[:6]
    return float(v1 @ constraint_matrix(k) @ v1)


def normalisation(samples: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre μ and scale s (RMS distance from μ) used for the change of variables x̃ = (x − μ)/s."""
    centre = samples.mean(axis=0)
    centred = samples - centre
    scale = float(np.sqrt(np.einsum("ij,ij->", centred, centred) / max(len(samples), 1)))
    return centre, (scale if scale > 0 else 1.0)


def scatter_matrix(samples: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    """S = D̃ᵀ D̃ of the normalised samples (10×10)."""
    d = design_matrix((samples - centre) / scale)
    return d.T @ d


def reduced_scatter(scatter: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M = S₁₁ − S₁₂ S₂₂⁻¹ S₂₁ and T = −S₂₂⁻¹ S₂₁ (so that v₂ = T v₁)."""
    s11, s12, s22 = scatter[:6, :6], scatter[:6, 6:], scatter[6:, 6:]
    t = -np.linalg.solve(s22, s12.T)
    return s11 + s12 @ t, t


def _constrained_eigenvector(m: np.ndarray, k: float) -> tuple[np.ndarray, float]:
    """v₁ with v₁ᵀ C₁ v₁ = 1 of the single positive eigenvalue of M v = λ C₁ v, and λ."""
    c1 = constraint_matrix(k)
    eigenvalues, eigenvectors = np.linalg.eig(np.linalg.solve(c1, m))
    eigenvalues = eigenvalues.real
    eigenvectors = eigenvectors.real
    constraint = np.einsum("ij,ik,kj->j", eigenvectors, c1, eigenvectors)
    admissible = np.flatnonzero(constraint > 0)
    if admissible.size == 0:
        raise np.linalg.LinAlgError("no eigenvector satisfies the ellipsoid constraint")
    best = admissible[np.argmin(eigenvalues[admissible])]
    v1 = eigenvectors[:, best] / np.sqrt(constraint[best])
    return v1, float(v1 @ m @ v1)


def _denormalise(n_tilde: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    """Coefficients in the original units from those in x̃ = (x − μ)/s (A unchanged)."""
    a_tilde = Quadric(n_tilde, 0.0, 0.0, 0).quadratic
    u_tilde = n_tilde[6:9]
    u = -a_tilde @ centre + scale * u_tilde
    d = centre @ a_tilde @ centre - 2 * scale * (u_tilde @ centre) + scale**2 * n_tilde[9]
    return np.concatenate((n_tilde[:6], u, [d]))


def fit_quadric_from_scatter(
    scatter: np.ndarray, centre: np.ndarray, scale: float, count: int, k: float = K_PAPER
) -> Quadric:
    """The constrained fit for a given k from a normalised scatter matrix (see `fit_quadric`)."""
    m, t = reduced_scatter(scatter)
    v1, distance = _constrained_eigenvector(m, k)
    n_tilde = np.concatenate((v1, t @ v1))
    coefficients = _denormalise(n_tilde, centre, scale)
    return Quadric(coefficients, max(distance, 0.0) * scale**4, float(k), count)


@dataclass(frozen=True)
class Prepared:
    """Normalisation and scatter matrix of a sample set, shared by fits for several k."""

    centre: np.ndarray
    scale: float
    scatter: np.ndarray
    count: int


def prepare(samples: np.ndarray) -> Prepared:
    """Centre, scale and S = D̃ᵀD̃ of (n, 3) samples."""
    samples = np.asarray(samples, dtype=float)
    centre, scale = normalisation(samples)
    return Prepared(centre, scale, scatter_matrix(samples, centre, scale), len(samples))


def fit_quadric(samples: np.ndarray | Prepared, k: float = K_PAPER) -> Quadric:
    """Least-squares quadric under k J − I² = 1 (the paper's fit for k = 4) of (n, 3) samples."""
    p = samples if isinstance(samples, Prepared) else prepare(samples)
    return fit_quadric_from_scatter(p.scatter, p.centre, p.scale, p.count, k)


def ellipsoid_check(coefficients: np.ndarray) -> bool:
    """True for a real, non-degenerate ellipsoid: A definite and (x−c)ᵀA(x−c) = cᵀAc − d > 0."""
    q = Quadric(np.asarray(coefficients, dtype=float), 0.0, 0.0, 0)
    a = q.quadratic
    if not np.all(np.isfinite(a)):
        return False
    sign = 1.0 if np.trace(a) >= 0 else -1.0
    a = sign * a
    eigenvalues = np.linalg.eigvalsh(a)
    if eigenvalues[0] <= 1e-12 * max(abs(eigenvalues[-1]), 1e-300):
        return False
    centre = -np.linalg.solve(a, sign * q.linear)
    return bool(centre @ a @ centre - sign * q.constant > 0)


def search_k(
    samples: np.ndarray | Prepared, k_max: float = K_MAX, iterations: int = 40
) -> tuple[Quadric, list[tuple[float, bool]]]:
    """Li & Griffiths' search over k for ellipsoids that k = 4 does not admit.

    k = 4 admits only ellipsoids whose shortest semi-axis is at least about half the longest; larger
    k admits more elongated ones but may also admit hyperboloids. Returns the fit for the largest k
    in [4, k_max] whose solution is still an ellipsoid (bisection in log k), and the trace of
    (k, is_ellipsoid) tried.
    """
    p = samples if isinstance(samples, Prepared) else prepare(samples)
    scatter, centre, scale, n = p.scatter, p.centre, p.scale, p.count
    trace: list[tuple[float, bool]] = []

    def attempt(k: float) -> Quadric | None:
        try:
            q = fit_quadric_from_scatter(scatter, centre, scale, n, k)
        except np.linalg.LinAlgError:
            trace.append((k, False))
            return None
        ok = q.is_ellipsoid()
        trace.append((k, ok))
        return q if ok else None

    top = attempt(k_max)
    if top is not None:
        return top, trace
    lo, hi = K_PAPER, k_max
    best = attempt(lo)
    if best is None:
        raise np.linalg.LinAlgError("the k = 4 fit is not a real ellipsoid")
    for _ in range(iterations):
        mid = float(np.sqrt(lo * hi))
        q = attempt(mid)
        if q is None:
            hi = mid
        else:
            lo, best = mid, q
        if hi / lo < 1.001:
            break
    return best, trace
