"""From a fitted ellipsoid to the hard- and soft-iron correction (Cui et al., section 3).

For `xᵀ A x + 2 uᵀ x + d = 0`: hard iron `b = −A⁻¹ u`; then `(m − b)ᵀ A (m − b) = ρ` with
`ρ = bᵀ A b − d`. With `A = Q Λ Qᵀ`, the symmetric `G = (B / √ρ) Q Λ^½ Qᵀ` maps every point of
the ellipsoid onto the sphere of radius B: `‖G (m − b)‖ = B`, `Gᵀ G = (B² / ρ) A`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.calibration.conic import Quadric


@dataclass(frozen=True)
class Ellipsoid:
    """Centre (hard iron), shape matrix A normalised so that (m − centre)ᵀ A (m − centre) = 1."""

    centre: np.ndarray
    shape: np.ndarray

    @property
    def semi_axes(self) -> np.ndarray:
        """Semi-axis lengths, ascending, in the samples' units."""
        return np.sort(1.0 / np.sqrt(np.linalg.eigvalsh(self.shape)))

    @property
    def axis_ratio(self) -> float:
        """Longest over shortest semi-axis (1 for a sphere)."""
        axes = self.semi_axes
        return float(axes[-1] / axes[0])

    @property
    def mean_radius(self) -> float:
        """Geometric mean of the semi-axes (radius of the sphere of equal volume)."""
        return float(np.prod(self.semi_axes) ** (1.0 / 3.0))

    def soft_iron(self, field: float) -> np.ndarray:
        """Symmetric G with ‖G (m − centre)‖ = field on the ellipsoid (G = field · A^½)."""
        eigenvalues, q = np.linalg.eigh(self.shape)
        return field * (q * np.sqrt(eigenvalues)) @ q.T


def ellipsoid_from_quadric(quadric: Quadric) -> Ellipsoid:
    """Centre −A⁻¹[p q r]ᵀ and A/ρ of a quadric that is an ellipsoid; ValueError otherwise."""
    a = quadric.quadratic
    u = quadric.linear
    d = quadric.constant
    if np.trace(a) < 0:
        a, u, d = -a, -u, -d
    eigenvalues = np.linalg.eigvalsh(a)
    if eigenvalues[0] <= 0:
        raise ValueError("quadric is not an ellipsoid: A is not definite")
    centre = -np.linalg.solve(a, u)
    rho = float(centre @ a @ centre - d)
    if rho <= 0:
        raise ValueError("quadric is an imaginary ellipsoid: (m − b)ᵀA(m − b) = ρ ≤ 0")
    return Ellipsoid(centre=centre, shape=a / rho)


def sphere_fit(samples: np.ndarray) -> Ellipsoid:
    """Linear least-squares sphere ‖m − c‖² = r² (2 cᵀm + (r² − ‖c‖²) = ‖m‖²), as an Ellipsoid."""
    samples = np.asarray(samples, dtype=float)
    mean = samples.mean(axis=0)
    x = samples - mean
    design = np.column_stack((2 * x, np.ones(len(x))))
    solution, *_ = np.linalg.lstsq(design, np.einsum("ij,ij->i", x, x), rcond=None)
    centre = solution[:3]
    radius_sq = solution[3] + centre @ centre
    if radius_sq <= 0:
        raise ValueError("sphere fit has no real radius")
    return Ellipsoid(centre=centre + mean, shape=np.eye(3) / radius_sq)
