"""Non-rigid Coherent Point Drift (Myronenko & Song 2010): a smooth displacement field
v(x) = sum_m G(x, y_m) W_m that drifts one point set onto another.

Two users: the `cpd` correspondence baseline (correspondence/baselines.py), and the
warps' optional CPD start (training/fit_warp.py), which fits this field first and lets
the LSTM learn the rest. numpy float64: M is about 1000 and each EM step is one dense
[M, M] solve, which LAPACK does well on a CPU.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class CPDConfig:
    """Non-rigid Coherent Point Drift, in unit-cube units (largest extent 1)."""

    num_points: int = 1000  # surface samples of each shape that CPD registers.
    alpha: float = 2.0  # lambda: weight of the motion-coherence prior (pycpd's default).
    beta: float = 2.0  # width of G (pycpd's default; best of 0.1-2 on TEST_SEEDS pairs).
    outlier_weight: float = 0.0  # w: share of the target explained by uniform outliers.
    max_iterations: int = 50  # EM iterations.
    tolerance: float = 1e-6  # stop when sigma^2 changes by less than this.
    num_eigen: int = 0  # low-rank G from its top eigenvectors (fast CPD); 0: exact solve.
    seed: int = 0  # sampling seed of the surface points (the same for both shapes).


@dataclasses.dataclass
class CPDResult:
    """A fitted CPD displacement field v(x) = sum_m G(x, y_m) W_m.

    Attributes:
      source: the moving points Y [M, 3].
      weights: W [M, 3].
      beta: kernel width.
      sigma2: final variance of the mixture.
      iterations: EM iterations run.
    """

    source: np.ndarray
    weights: np.ndarray
    beta: float
    sigma2: float
    iterations: int

    def displacement(self, points: np.ndarray) -> np.ndarray:
        """v at points [N, 3] -> [N, 3]."""
        return gaussian_kernel(points, self.source, self.beta) @ self.weights

    def transform(self, points: np.ndarray) -> np.ndarray:
        """x + v(x) for points [N, 3] -> [N, 3]."""
        return np.asarray(points, np.float64) + self.displacement(points)


def _squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N, 3], [M, 3] -> [N, M] squared distances."""
    d2 = (a ** 2).sum(1)[:, None] + (b ** 2).sum(1)[None, :] - 2.0 * a @ b.T
    return np.maximum(d2, 0.0)


def gaussian_kernel(a: np.ndarray, b: np.ndarray, beta: float) -> np.ndarray:
    """G[n, m] = exp(-|a_n - b_m|^2 / (2 beta^2)). a: [N, 3], b: [M, 3] -> [N, M]."""
    return np.exp(-_squared_distances(np.asarray(a, np.float64), np.asarray(b, np.float64))
                  / (2.0 * beta ** 2))


def nonrigid_cpd(source: np.ndarray, target: np.ndarray,
                 config: CPDConfig = CPDConfig()) -> CPDResult:
    """Registers the source Y [M, 3] onto the target X [N, 3] with non-rigid CPD.

    EM on a Gaussian mixture centred at T = Y + G W (Myronenko & Song 2010, Fig. 4):
    E-step posteriors P [M, N]; M-step (G + lambda sigma^2 d(P1)^-1) W = d(P1)^-1 P X - Y,
    solved as (d(P1) G + lambda sigma^2 I) W = P X - d(P1) Y, which stays finite where
    a source point has no posterior mass; with num_eigen, G = Q L Q^T (top eigenpairs)
    and the Woodbury identity make each M-step O(M k^2).
    """
    y = np.asarray(source, np.float64)
    x = np.asarray(target, np.float64)
    (m, dim), n = y.shape, len(x)
    g = gaussian_kernel(y, y, config.beta)
    if config.num_eigen:
        values, vectors = np.linalg.eigh(g)
        keep = np.argsort(values)[::-1][:config.num_eigen]
        values, vectors = np.maximum(values[keep], 1e-12), vectors[:, keep]
    w = np.zeros_like(y)
    moved = y.copy()
    sigma2 = float(_squared_distances(x, y).sum() / (dim * m * n))
    iterations = 0
    for iterations in range(1, config.max_iterations + 1):
        # E-step, with the shift by the row minimum so tiny sigma^2 does not underflow.
        d2 = _squared_distances(moved, x)  # [M, N]
        logits = -d2 / (2.0 * sigma2)
        shift = logits.max(axis=0, keepdims=True)
        p = np.exp(logits - shift)
        denominator = p.sum(axis=0, keepdims=True)
        if config.outlier_weight > 0:
            # The uniform outlier term c, scaled by the same shift (in log space).
            log_c = (0.5 * dim * np.log(2.0 * np.pi * sigma2) + np.log(config.outlier_weight)
                     - np.log1p(-config.outlier_weight) + np.log(m / n))
            denominator = denominator + np.exp(np.minimum(log_c - shift, 700.0))
        p /= denominator
        p1 = p.sum(axis=1)  # [M]
        pt1 = p.sum(axis=0)  # [N]
        px = p @ x  # [M, 3]
        total = max(float(p1.sum()), 1e-12)
        # M-step.
        lam = config.alpha * sigma2
        rhs = px - p1[:, None] * y
        if config.num_eigen:
            # (A + Q L Q^T)^-1 with A = lam d(P1)^-1: A^-1 = d(P1) / lam.
            a_inv_rhs = rhs / lam
            a_inv_q = p1[:, None] * vectors / lam
            inner = np.diag(1.0 / values) + vectors.T @ a_inv_q
            w = a_inv_rhs - a_inv_q @ np.linalg.solve(inner, vectors.T @ a_inv_rhs)
            gw = vectors @ (values[:, None] * (vectors.T @ w))
        else:
            w = np.linalg.solve(p1[:, None] * g + lam * np.eye(m), rhs)
            gw = g @ w
        moved = y + gw
        previous = sigma2
        sigma2 = float((pt1 @ (x ** 2).sum(1) - 2.0 * (px * moved).sum()
                        + p1 @ (moved ** 2).sum(1)) / (total * dim))
        sigma2 = max(sigma2, 1e-10)
        if abs(previous - sigma2) < config.tolerance:
            break
    return CPDResult(source=y, weights=w, beta=config.beta, sigma2=sigma2,
                     iterations=iterations)
