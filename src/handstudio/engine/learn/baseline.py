"""The paper's baseline model, docs/method.md section 5.2, eq. (25)-(26): personalise every subject
separately, divide by its scale, PCA.

Per subject s a personalised mesh V^s (M, 3), skeleton L^s (B, 3) and scale beta_0^s (a
size relative to the template, about 1, like beta_1) give

    p^s = vec([V^s L^s]) / beta_0^s                  (D,), D = 3 (M + B), C order        (25)
    p^s = p_bar + sum_k alpha_k^s p_k                p_k orthonormal PCA directions       (26)

As a HandModel (eq. (1)-(2)) this is
    V_1, L_1  = p_bar                                 (the scale-free mean hand)
    V_k, L_k  = sigma_{k-1} p_{k-1}   for k >= 2      sigma = the sample standard deviation
                                                      of alpha along p (ddof = 1)
so a coefficient of 1 on an offset component is one standard deviation of the training
subjects, matching the shape prior (17), and subject s has

    beta_1^s = beta_0^s,   beta_k^s = beta_0^s alpha_{k-1}^s / sigma_{k-1}   (k >= 2),

for which V(beta^s) = sum_k beta_k^s V_k = beta_0^s p^s = [V^s L^s] exactly when all
components are kept.

K counts the mean as a component, as the paper does ("K = 4 on real data" is the mean
and three directions); `K=None` picks the smallest K whose directions explain at least
`variance` (default 90 %) of the training variance.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import HandModel, validate_model


@dataclass(frozen=True, eq=False)
class BaselineInfo:
    """What the PCA found.

    mean               : (D,) p_bar, D = 3 (M + B)
    directions         : (R, D) orthonormal p_k, R = numerical rank of the centred data
    sigma              : (R,) standard deviation of the coefficients along each direction
    variance_fraction  : (R,) share of the total training variance per direction (sums to 1)
    cumulative         : (R + 1,) variance explained by the mean plus the first j directions,
                         j = 0..R (cumulative[0] = 0: the mean alone explains no variance)
    K                  : number of components of the returned model (mean included)
    n_subjects         : S
    """

    mean: np.ndarray
    directions: np.ndarray
    sigma: np.ndarray
    variance_fraction: np.ndarray
    cumulative: np.ndarray
    K: int
    n_subjects: int

    @property
    def explained(self) -> float:
        """Fraction of the training variance the returned model's K - 1 directions explain."""
        return float(self.cumulative[self.K - 1])

    def as_dict(self) -> dict:
        """JSON-friendly summary (no big arrays)."""
        return {"K": self.K, "n_subjects": self.n_subjects, "explained": self.explained,
                "variance_fraction": [float(v) for v in self.variance_fraction],
                "sigma": [float(v) for v in self.sigma]}


def _stack(Vs, Ls, scales, M=None, B=None, who="baseline"):
    Vs = np.asarray(Vs, float)
    Ls = np.asarray(Ls, float)
    if Vs.ndim != 3 or Vs.shape[2] != 3 or Ls.ndim != 3 or Ls.shape[2] != 3:
        raise HandStudioError(f"{who}: meshes must be (S, M, 3) and skeletons (S, B, 3), got "
                              f"{Vs.shape} and {Ls.shape}")
    S = len(Vs)
    if len(Ls) != S or S == 0:
        raise HandStudioError(f"{who}: need the same non-zero number of meshes and skeletons "
                              f"(got {len(Vs)} and {len(Ls)})")
    if M is not None and (Vs.shape[1] != M or Ls.shape[1] != B):
        raise HandStudioError(f"{who}: subjects have {Vs.shape[1]} vertices and {Ls.shape[1]} "
                              f"bones, the model {M} and {B}")
    if not (np.all(np.isfinite(Vs)) and np.all(np.isfinite(Ls))):
        raise HandStudioError(f"{who}: meshes or skeletons contain NaN or infinite values")
    X = np.concatenate([Vs.reshape(S, -1), Ls.reshape(S, -1)], axis=1)   # vec([V^s L^s])
    if scales is None:
        return X, None
    scales = np.asarray(scales, float).ravel()
    if scales.shape != (S,) or not np.all(np.isfinite(scales)) or np.any(scales <= 0):
        raise HandStudioError(f"{who}: need one finite positive scale per subject ({S}), got "
                              f"{np.asarray(scales).shape}")
    return X, scales


def choose_k(variance_fraction, variance: float = 0.9) -> int:
    """Smallest K (mean counted) whose K - 1 directions explain >= `variance`, eq. (26)."""
    if not 0.0 < variance <= 1.0:
        raise HandStudioError(f"baseline: variance must be in (0, 1], got {variance}")
    cum = np.cumsum(np.asarray(variance_fraction, float))
    if cum.size == 0:
        return 1
    j = int(np.searchsorted(cum, variance - 1e-12))   # first j with cum[j] >= variance
    return 1 + min(j + 1, cum.size)


def pca_model(template_model: HandModel, Vs, Ls, scales, K: int | None = None,
              variance: float = 0.9) -> tuple:
    """The baseline HandModel from personalised subjects, eq. (25)-(26).

    template_model : HandModel giving topology, skeleton structure, Q, DOF table, rings and
                     skin weights (the template's, as in the paper's baseline)
    Vs, Ls         : (S, M, 3), (S, B, 3) personalised meshes and skeletons (m)
    scales         : (S,) beta_0^s, positive (relative to the template, about 1)
    K              : components including the mean, 1 <= K <= 1 + rank; None: the
                     `variance` rule
    Returns (model with V (K, M, 3), L (K, B, 3), BaselineInfo). The model's meta records
    {"kind": "pca-baseline", ...} with the explained variance.
    """
    M, B = template_model.n_vertices, template_model.n_bones
    X, scales = _stack(Vs, Ls, scales, M, B)
    S = len(X)
    P = X / scales[:, None]                                   # p^s, eq. (25)
    mean = P.mean(axis=0)
    C = P - mean
    if S >= 2:
        _, sv, Wt = np.linalg.svd(C, full_matrices=False)
        # numerical rank relative to the data's own size (not to sv[0], which is itself
        # round-off when the subjects are all the same shape)
        tol = max(C.shape) * np.finfo(float).eps * float(np.abs(P).max()) * np.sqrt(S)
        keep = sv > max(tol, 1e-300)
        sv, Wt = sv[keep], Wt[keep]
    else:
        sv, Wt = np.zeros(0), np.zeros((0, P.shape[1]))
    # sign convention: the largest-magnitude entry of every direction is positive
    if len(Wt):
        flip = np.sign(Wt[np.arange(len(Wt)), np.abs(Wt).argmax(axis=1)])
        Wt = Wt * flip[:, None]
    var = sv ** 2
    frac = var / var.sum() if var.size else np.zeros(0)
    sigma = sv / np.sqrt(max(S - 1, 1))
    cumulative = np.concatenate([[0.0], np.cumsum(frac)])
    R = len(sv)
    rule = K is None
    if K is None:
        K = choose_k(frac, variance)
    K = int(K)
    if not 1 <= K <= R + 1:
        raise HandStudioError(f"baseline: K must be between 1 and {R + 1} (the mean plus the "
                              f"{R} directions {S} subjects give), got {K}")
    basis = np.concatenate([mean[None], sigma[:K - 1, None] * Wt[:K - 1]], axis=0)  # (K, D)
    V = basis[:, :3 * M].reshape(K, M, 3)
    L = basis[:, 3 * M:].reshape(K, B, 3)
    info = BaselineInfo(mean=mean, directions=Wt, sigma=sigma, variance_fraction=frac,
                        cumulative=cumulative, K=K, n_subjects=S)
    meta = dict(template_model.meta)
    meta.update({"kind": "pca-baseline", "paper": "Khamis et al. 2015, eq. (25)-(26)",
                 "n_subjects": S, "explained_variance": info.explained,
                 "variance_rule": float(variance) if rule else None,
                 "basis_scaling": "offset components are one standard deviation"})
    model = template_model.with_basis(V, L, template_model.weights, meta=meta)
    validate_model(model, "baseline model")
    return model, info


def project_subjects(model: HandModel, Vs, Ls, scales=None) -> np.ndarray:
    """beta^s (S, K) of subjects in a (baseline or any) model, eq. (1)-(2).

    With `scales` given, beta_1^s = beta_0^s and the other coefficients are the least-
    squares fit of [V^s L^s] - beta_0^s [V_1 L_1] by the offsets [V_k L_k], k >= 2; for the
    PCA model from `pca_model` this is the orthogonal projection, and exact when the
    subjects are training subjects and all components are kept. With scales=None every
    beta_k (beta_1 too) is fitted by least squares.
    """
    X, scales = _stack(Vs, Ls, scales, model.n_vertices, model.n_bones, who="project_subjects")
    K = model.K
    Bm = np.concatenate([model.V.reshape(K, -1), model.L.reshape(K, -1)], axis=1)   # (K, D)
    if scales is None:
        beta, *_ = np.linalg.lstsq(Bm.T, X.T, rcond=None)
        return beta.T
    betas = np.zeros((len(X), K))
    betas[:, 0] = scales
    if K > 1:
        Y = X - scales[:, None] * Bm[0]
        coef, *_ = np.linalg.lstsq(Bm[1:].T, Y.T, rcond=None)
        betas[:, 1:] = coef.T
    return betas


def reconstruct(model: HandModel, betas) -> tuple:
    """V(beta), L(beta) for a batch of betas (S, K): ((S, M, 3), (S, B, 3)), eq. (1)-(2)."""
    betas = np.atleast_2d(np.asarray(betas, float))
    if betas.shape[1] != model.K:
        raise HandStudioError(f"reconstruct: betas have {betas.shape[1]} entries, the model "
                              f"{model.K} components")
    # s: subject, k: component
    return (np.einsum("sk,kmi->smi", betas, model.V),
            np.einsum("sk,kbi->sbi", betas, model.L))
