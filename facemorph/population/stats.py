"""The population maths on plain arrays: mean, per-node spread, PCA modes and what moves along them."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import MeshError, PopulationError  # PopulationError re-exported: it lived here


def parameter_matrix(params: Sequence) -> np.ndarray:
    """Stack nodal parameters of N meshes of one topology — each ``(P, 3)`` (tensor, array or HermiteMesh) —
    into the ``(N, 3P)`` matrix of flattened parameter vectors (row-major: node parameter p, coordinate c at
    ``3p + c``)."""
    rows = []
    for x in params:
        x = getattr(x, "params", x)
        if hasattr(x, "detach"):
            x = x.detach().cpu().double().numpy()
        rows.append(np.asarray(x, dtype=np.float64).reshape(-1))
    if not rows:
        return np.zeros((0, 0))
    return np.stack(rows)


def population_mean(X: np.ndarray) -> np.ndarray:
    """The mean parameter vector ``(D,)`` of ``X`` ``(N, D)``. Hermite nodal parameters (positions and
    derivatives) enter a mesh linearly, so the mean vector is the mesh whose every point (and derivative) is the
    mean of the subjects' points at that material point: a valid mesh of the same topology."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or len(X) == 0:
        raise PopulationError(f"population_mean needs an (N >= 1, D) matrix, got shape {X.shape}")
    return X.mean(axis=0)


def node_positions(mesh, params=None) -> np.ndarray:
    """Node positions ``(..., Nn, 3)``: each node's value row (label 0, version 1) of ``params`` (default
    ``mesh.params``, any batch shape)."""
    u = mesh.params if params is None else params
    if hasattr(u, "detach"):
        u = u.detach().cpu().double().numpy()
    u = np.asarray(u, dtype=np.float64)
    rows = np.full(mesh.n_nodes, -1, dtype=np.int64)
    sel = np.nonzero((mesh.param_label == 0) & (mesh.param_version == 1))[0]
    rows[mesh.param_node[sel]] = sel
    if (rows < 0).any():
        raise MeshError(f"{int((rows < 0).sum())} node(s) have no value parameter")
    return u[..., rows, :]


def node_spread(positions: np.ndarray) -> np.ndarray:
    """RMS distance of each node from the population mean: ``positions (N, Nn, 3)`` → ``(Nn,)`` mm,
    sqrt((1/N) Σᵢ ‖xᵢ − x̄‖²) (the population, not the sample, RMS: 0 for one subject)."""
    x = np.asarray(positions, dtype=np.float64)
    if x.ndim != 3 or x.shape[-1] != 3 or len(x) == 0:
        raise PopulationError(f"node_spread needs positions of shape (N >= 1, Nn, 3), got {x.shape}")
    d = x - x.mean(axis=0, keepdims=True)
    return np.sqrt((d**2).sum(-1).mean(0))


@dataclass
class PCAResult:
    """Principal modes of ``X`` ``(N, D)`` by SVD of the centred rows, Xc = U S Vᵀ.

    Attributes:
        mean: ``(D,)``.
        components: ``(K, D)`` unit mode directions (rows of Vᵀ; sign fixed so each one's largest entry is
            positive).
        singular_values: ``(K,)``.
        variance: ``(K,)`` S²/(N − 1) (the sample variance along each mode).
        std: ``(K,)`` sqrt(variance) (σ, in the units of X).
        explained_variance_ratio: ``(K,)`` S²/ΣS² (over all non-zero modes, not only the K kept).
        scores: ``(N, K)`` each subject's coordinates along the modes, Xc Vᵀ = U S.
        total_variance: ΣS²/(N − 1).
    """

    mean: np.ndarray
    components: np.ndarray
    singular_values: np.ndarray
    variance: np.ndarray
    std: np.ndarray
    explained_variance_ratio: np.ndarray
    scores: np.ndarray
    total_variance: float

    @property
    def n_modes(self) -> int:
        return len(self.singular_values)

    def shape(self, k: int, c: float) -> np.ndarray:
        """The parameter vector ``mean + c σ_k v_k`` (k from 0)."""
        return self.mean + c * self.std[k] * self.components[k]


def pca_modes(X: np.ndarray, k: int | None = None, rtol: float = 1e-10) -> PCAResult:
    """PCA of the rows of ``X`` ``(N, D)``: at most ``min(N − 1, D)`` modes, those with a singular value
    above ``rtol`` × ‖X‖ (none for one subject, or identical subjects); ``k`` keeps the first k."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or len(X) == 0:
        raise PopulationError(f"pca_modes needs an (N >= 1, D) matrix, got shape {X.shape}")
    N, D = X.shape
    mean = X.mean(axis=0)
    Xc = X - mean
    if N < 2:
        U, S, Vt = np.zeros((N, 0)), np.zeros(0), np.zeros((0, D))
    else:
        U, S, Vt = np.linalg.svd(Xc, full_matrices=False)
        # rounding of the centring leaves ~1e-16 |X| in identical or rank-deficient populations
        keep = S > rtol * max(float(np.linalg.norm(X)), np.finfo(float).tiny)
        keep[min(N - 1, D):] = False
        U, S, Vt = U[:, keep], S[keep], Vt[keep]
    total = float((S**2).sum())
    ratio = S**2 / total if total > 0 else np.zeros_like(S)
    if k is not None:
        U, S, Vt, ratio = U[:, :k], S[:k], Vt[:k], ratio[:k]
    # Deterministic signs: the entry of largest magnitude of each direction is positive.
    if len(S):
        sign = np.sign(Vt[np.arange(len(S)), np.abs(Vt).argmax(axis=1)])
        sign[sign == 0] = 1.0
        U, Vt = U * sign, Vt * sign[:, None]
    var = S**2 / (N - 1) if N > 1 else np.zeros_like(S)
    return PCAResult(mean, Vt, S, var, np.sqrt(var), ratio, U * S, total / (N - 1) if N > 1 else 0.0)


def mode_displacements(B: np.ndarray, pca: PCAResult) -> np.ndarray:
    """How another block of variables ``B`` ``(N, Db)`` of the same subjects (e.g. a muscle's parameters)
    moves along each mode: ``(K, Db)``, the regression of the centred B on the standardised scores,
    Bcᵀ U / sqrt(N − 1). For the block the PCA was made of, row k is σ_k v_k exactly, so the shape at
    ``mean_B + c · row k`` is the same mode at c σ."""
    B = np.asarray(B, dtype=np.float64)
    N = len(B)
    if N != len(pca.scores):
        raise PopulationError(f"mode_displacements: {N} rows, the PCA has {len(pca.scores)} subjects")
    if pca.n_modes == 0:
        return np.zeros((0, B.shape[1]))
    U = pca.scores / pca.singular_values  # (N, K), orthonormal columns
    return (B - B.mean(axis=0)).T.dot(U).T / math.sqrt(N - 1)

