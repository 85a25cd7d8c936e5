"""An independent check of an H2 design (numpy and scipy only) and random small plants for property tests.

Nothing here calls jflex's cost, derivatives or certificate: the closed loop is assembled with numpy from the
LFT formulas, J = trace(C_cl L C_cl^T) with scipy's Lyapunov solver, its gradient from scipy's adjoint Lyapunov
solve, the margin constraint's gradient from scipy's left and right eigenvectors, and the relative KKT residual
from those (least-squares multiplier, clipped at 0).
"""

from __future__ import annotations

import numpy as np
import scipy.linalg


def closed_loop(plant, K):
    """(A_cl, B_cl, C_cl, D_cl) of ``plant`` under K = [[D_K, C_K], [B_K, A_K]] (u = D_K y + C_K x_K)."""
    A, B1, B2, C1, C2, D11, D12, D21 = (np.asarray(getattr(plant, a), dtype=float) for a in
                                        ("A", "B1", "B2", "C1", "C2", "D11", "D12", "D21"))
    nu, ny = B2.shape[1], C2.shape[0]
    DK, CK, BK, AK = K[:nu, :ny], K[:nu, ny:], K[nu:, :ny], K[nu:, ny:]
    Acl = np.block([[A + B2 @ DK @ C2, B2 @ CK], [BK @ C2, AK]])
    Bcl = np.vstack([B1 + B2 @ DK @ D21, BK @ D21])
    Ccl = np.hstack([C1 + D12 @ DK @ C2, D12 @ CK])
    Dcl = D11 + D12 @ DK @ D21
    return Acl, Bcl, Ccl, Dcl


def h2_squared(plant, K) -> float:
    """||T_zw||_2^2 under K by scipy (inf if the loop is unstable or D_cl != 0)."""
    Acl, Bcl, Ccl, Dcl = closed_loop(plant, K)
    if np.max(np.linalg.eigvals(Acl).real) >= 0 or np.any(Dcl != 0):
        return float("inf")
    L = scipy.linalg.solve_continuous_lyapunov(Acl, -Bcl @ Bcl.T)
    return float(np.trace(Ccl @ L @ Ccl.T))


def abscissa(plant, K) -> float:
    return float(np.max(np.linalg.eigvals(closed_loop(plant, K)[0]).real))


def _augmented(plant, order):
    """A~, B~, C~, B1~, C1~, D12~, D21~ of the static feedback K on the plant with a controller of ``order``."""
    A, B1, B2, C1, C2, D12, D21 = (np.asarray(getattr(plant, a), dtype=float) for a in
                                   ("A", "B1", "B2", "C1", "C2", "D12", "D21"))
    n, k, nu, ny = A.shape[0], order, B2.shape[1], C2.shape[0]
    Z = np.zeros
    return (np.block([[A, Z((n, k))], [Z((k, n)), Z((k, k))]]), np.block([[B2, Z((n, k))], [Z((k, nu)), np.eye(k)]]),
            np.block([[C2, Z((ny, k))], [Z((k, n)), np.eye(k)]]), np.vstack([B1, Z((k, B1.shape[1]))]),
            np.hstack([C1, Z((C1.shape[0], k))]), np.hstack([D12, Z((D12.shape[0], k))]),
            np.vstack([D21, Z((k, D21.shape[1]))]))


def independent_kkt(plant, K, free, margin: float) -> dict:
    """The relative KKT residual of K for min J s.t. alpha(A_cl) <= -margin over the entries of K where ``free`` is
    True, in the measure of the certificate: max_i |x_i (dJ/dx_i + nu dalpha/dx_i)| / J.

    dJ/dK = 2 (B~^T S L C~^T + D12~^T C_cl L C~^T + B~^T S B_cl D21~^T) from scipy's two Lyapunov solves
    (A_cl L + L A_cl^T + B_cl B_cl^T = 0, A_cl^T S + S A_cl + C_cl^T C_cl = 0); dalpha/dK = Re(B~^T conj(u) (C~ v)^T)
    / Re(u^H v) from scipy's left and right eigenvectors of the rightmost eigenvalue; nu >= 0 by least squares where
    the margin is within 1e-4 of its bound.

    Returns:
        dict with J (scipy, from L), J_dual (scipy, trace(B_cl^T S B_cl)), alpha, the residual ``kkt`` and ``nu``.
    """
    K = np.asarray(K, dtype=float)
    nu_, ny_ = np.asarray(plant.B2).shape[1], np.asarray(plant.C2).shape[0]
    order = K.shape[0] - nu_
    At, Bt, Ct, B1t, C1t, D12t, D21t = _augmented(plant, order)
    Acl, Bcl, Ccl = At + Bt @ K @ Ct, B1t + Bt @ K @ D21t, C1t + D12t @ K @ Ct
    L = scipy.linalg.solve_continuous_lyapunov(Acl, -Bcl @ Bcl.T)
    S = scipy.linalg.solve_continuous_lyapunov(Acl.T, -Ccl.T @ Ccl)
    J = float(np.trace(Ccl @ L @ Ccl.T))
    J_dual = float(np.trace(Bcl.T @ S @ Bcl))  # the same J from the other Lyapunov equation: scipy's own rounding
    gJ = 2 * (Bt.T @ S @ L @ Ct.T + D12t.T @ Ccl @ L @ Ct.T + Bt.T @ S @ Bcl @ D21t.T)
    lam, U, V = scipy.linalg.eig(Acl, left=True, right=True)
    r = int(np.argmax(lam.real))
    u, v = U[:, r], V[:, r]
    gc = np.real(np.outer(Bt.T @ np.conj(u), Ct @ v) / (np.conj(u) @ v))
    alpha = float(lam[r].real)
    # the entries free to move: those of ``free`` whose change keeps D_cl = 0 (where D21 != 0 and D12 has full
    # column rank, D_K is fixed by the finite-norm condition)
    def moved(j):
        Kp = K.copy().ravel()
        Kp[j] += 1.0
        return Kp.reshape(K.shape)

    idx = np.array([j for j in np.flatnonzero(np.asarray(free).ravel())
                    if not np.any(closed_loop(plant, moved(j))[3] != 0)], dtype=int)
    x, g, c = K.ravel()[idx], gJ.ravel()[idx], gc.ravel()[idx]
    nu = 0.0
    if alpha >= -margin * (1 + 1e-4):
        a, b = x * c, x * g
        nu = max(0.0, -float(a @ b) / float(a @ a)) if a @ a > 0 else 0.0
    return dict(J=J, J_dual=J_dual, alpha=alpha, kkt=float(np.max(np.abs(x * (g + nu * c)), initial=0.0) / J),
                nu=nu)


def random_plant(rng, *, unstable: bool, d21: bool, s_w: float = 1.0, s_z: float = 1.0, n_x: int = 3):
    """A random plant (n_w = 2, n_u = 1, n_z = 2, n_y = 2): A with spectral abscissa in [0.1, 1] (unstable) or
    [-2, -0.1] (stable), Gaussian B1, B2, C1, C2, D12 = [0; 1], D21 = 0 or Gaussian (then D_K D21 = 0 forces
    D_K = 0 for a finite norm), w in units s_w and z in units s_z (B1, D21 times s_w; C1, D12 times s_z)."""
    import jflex

    A = rng.normal(size=(n_x, n_x))
    target = rng.uniform(0.1, 1.0) if unstable else -rng.uniform(0.1, 2.0)
    A = A + (target - np.max(np.linalg.eigvals(A).real)) * np.eye(n_x)
    B1 = rng.normal(size=(n_x, 2))
    C1 = rng.normal(size=(2, n_x))
    D21 = rng.normal(size=(2, 2)) if d21 else np.zeros((2, 2))
    return jflex.Plant(A=A, B1=B1 * s_w, B2=rng.normal(size=(n_x, 1)), C1=C1 * s_z, C2=rng.normal(size=(2, n_x)),
                       D12=np.array([[0.0], [s_z]]), D21=D21 * s_w)
