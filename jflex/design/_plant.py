"""A linear plant in LFT form, the general problem of fixed-order output-feedback design.

Continuous time (the COMPleib convention):

    dx/dt = A x + B1 w + B2 u,
    z     = C1 x + D11 w + D12 u,
    y     = C2 x + D21 w            (D22 = 0),

with w the disturbance, u the control, z the performance output and y the measurement.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..validation import as_matrix, as_square


class Plant(eqx.Module):
    """A continuous-time plant in LFT form (module docstring), validated at construction.

    Attributes:
        A: (n_x, n_x) state matrix.
        B1: (n_x, n_w) disturbance input.
        B2: (n_x, n_u) control input.
        C1: (n_z, n_x) performance output.
        C2: (n_y, n_x) measurement.
        D11: (n_z, n_w) disturbance feedthrough to z (zeros by default).
        D12: (n_z, n_u) control feedthrough to z.
        D21: (n_y, n_w) disturbance feedthrough to y.
        name: a label (static; e.g. the COMPleib name).

    Raises (at construction):
        TypeError: a complex matrix.
        ValueError: a non-finite entry, a matrix that is not 2-D, or shapes that do not fit together (the
            message names the matrix and the shape it should have).
    """

    A: Float[Array, "nx nx"]
    B1: Float[Array, "nx nw"]
    B2: Float[Array, "nx nu"]
    C1: Float[Array, "nz nx"]
    C2: Float[Array, "ny nx"]
    D11: Float[Array, "nz nw"]
    D12: Float[Array, "nz nu"]
    D21: Float[Array, "ny nw"]
    name: str = eqx.field(static=True, default="")

    def __init__(self, A, B1, B2, C1, C2, D11=None, D12=None, D21=None, name: str = ""):
        A = as_square("Plant.A", A)
        B1, B2, C1, C2 = (as_matrix(f"Plant.{n}", v) for n, v in (("B1", B1), ("B2", B2), ("C1", C1), ("C2", C2)))
        nx = A.shape[0]
        for label, M, axis in (("B1", B1, 0), ("B2", B2, 0), ("C1", C1, 1), ("C2", C2, 1)):
            if M.shape[axis] != nx:
                raise ValueError(f"Plant.{label} has shape {M.shape}: its {'rows' if axis == 0 else 'columns'} "
                                 f"must match A's {nx} states")
        nw, nu, nz, ny = B1.shape[1], B2.shape[1], C1.shape[0], C2.shape[0]
        if A.shape[0] == 0:
            raise ValueError("Plant needs at least one state (n_x >= 1): a static map has no H2 norm to minimise "
                             "over a dynamic controller (its closed loop is D11 + D12 D_K D21)")
        if nu == 0 or ny == 0:
            raise ValueError(f"Plant needs at least one control and one measurement, got n_u = {nu}, n_y = {ny}")

        def feed(label, M, shape):
            if M is None:
                return jnp.zeros(shape)
            M = as_matrix(f"Plant.{label}", M)
            if M.shape != shape:
                raise ValueError(f"Plant.{label} must have shape {shape} (n_z, n_w, n_u, n_y = {nz}, {nw}, {nu}, "
                                 f"{ny}), got {M.shape}")
            return M

        D11, D12, D21 = feed("D11", D11, (nz, nw)), feed("D12", D12, (nz, nu)), feed("D21", D21, (ny, nw))
        self.A, self.B1, self.B2, self.C1, self.C2 = A, B1, B2, C1, C2
        self.D11, self.D12, self.D21 = D11, D12, D21
        self.name = str(name)

    @property
    def dimensions(self) -> dict:
        """The sizes n_x, n_w, n_u, n_z, n_y."""
        return dict(n_x=self.A.shape[0], n_w=self.B1.shape[1], n_u=self.B2.shape[1], n_z=self.C1.shape[0],
                    n_y=self.C2.shape[0])

    @classmethod
    def from_lq(cls, A, B, C, Q, R, X0, name: str = "") -> "Plant":
        """The plant whose squared H2 norm is the LQ cost trace(P X0) of Moerder and Calise.

        For u = K y, y = C x, the cost E[int x^T Q x + u^T R u dt] over initial states of covariance
        X0 is trace(P X0) with (A + B K C)^T P + P (A + B K C) + Q + C^T K^T R K C = 0: the H2 norm
        squared of B1 = X0^(1/2), C1 = [Q^(1/2); 0], D12 = [0; R^(1/2)], D21 = 0.

        Arguments:
            A, B, C: the plant (n, n), (n, m), (r, n).
            Q: (n, n) symmetric positive semi-definite state weight.
            R: (m, m) symmetric positive definite control weight.
            X0: (n, n) symmetric positive semi-definite initial-state covariance.
            name: a label.

        Returns:
            The `Plant`.

        Raises:
            ValueError: a weight that is not symmetric, or not positive (semi-)definite.
        """
        A = np.asarray(as_square("A", A))
        B, C = np.asarray(as_matrix("B", B)), np.asarray(as_matrix("C", C))
        n, m = B.shape

        def root(label, M, size, definite):
            M = np.asarray(as_square(label, M))
            if M.shape != (size, size):
                raise ValueError(f"Plant.from_lq: {label} must be ({size}, {size}), got {M.shape}")
            if not np.allclose(M, M.T, rtol=1e-12, atol=1e-14 * max(1.0, np.abs(M).max())):
                raise ValueError(f"Plant.from_lq: {label} must be symmetric")
            w, V = np.linalg.eigh(0.5 * (M + M.T))
            floor = -1e-12 * max(1.0, np.abs(w).max())
            if (w <= 0).any() if definite else (w < floor).any():
                raise ValueError(f"Plant.from_lq: {label} must be positive {'definite' if definite else 'semi-definite'}")
            return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T

        Qh, Rh, Xh = root("Q", Q, n, False), root("R", R, m, True), root("X0", X0, n, False)
        C1 = np.vstack([Qh, np.zeros((m, n))])
        D12 = np.vstack([np.zeros((n, m)), Rh])
        return cls(A, Xh, B, C1, C, D12=D12, D21=np.zeros((C.shape[0], n)), name=name)

    @classmethod
    def from_statespace(cls, sys, n_w: int, n_z: int, name: str = "") -> "Plant":
        """The plant of a python-control ``StateSpace`` with inputs (w, u) and outputs (z, y).

        Arguments:
            sys: a continuous-time ``control.StateSpace`` (anything with ``A, B, C, D`` and ``dt`` in {0, None}).
            n_w: the number of disturbance inputs (the first n_w inputs; the rest are controls).
            n_z: the number of performance outputs (the first n_z outputs; the rest are measurements).
            name: a label.

        Returns:
            The `Plant`; D22 (measurement feedthrough of u) must be zero.

        Raises:
            ValueError: a discrete-time system, n_w or n_z out of range, or D22 != 0.
        """
        if not all(hasattr(sys, k) for k in "ABCD"):
            hint = (": convert it to a state-space realisation first, e.g. control.ss(sys)"
                    if type(sys).__name__ == "TransferFunction" else "")
            raise ValueError(f"Plant.from_statespace needs a state-space system (A, B, C, D), got "
                             f"{type(sys).__name__}{hint}")
        dt = getattr(sys, "dt", 0)
        if dt not in (0, None):
            raise ValueError(f"Plant.from_statespace needs a continuous-time system, got dt = {dt}")
        raw = {k: np.asarray(getattr(sys, k)) for k in "ABCD"}
        for k, M in raw.items():
            if np.iscomplexobj(M) and np.any(np.imag(M) != 0):
                raise ValueError(f"Plant.from_statespace: {k} has complex entries; jflex designs real plants")
        E = getattr(sys, "E", None)
        if E is not None and not (np.shape(E) == raw["A"].shape and np.allclose(np.asarray(E), np.eye(len(E)))):
            raise ValueError("Plant.from_statespace: a descriptor system (E != I) is not supported; give E^-1 A, "
                             "E^-1 B where E is invertible")
        A, B, C, D = (np.real(raw[k]).astype(float) for k in "ABCD")
        m, p = B.shape[1], C.shape[0]
        for label, k, total in (("n_w", n_w, m), ("n_z", n_z, p)):
            if not (isinstance(k, (int, np.integer)) and 0 < k < total):
                raise ValueError(f"{label} = {k!r} must be an integer in [1, {total - 1}] for a system with "
                                 f"{m} inputs and {p} outputs")
        if np.any(D[n_z:, n_w:] != 0):
            raise ValueError("Plant.from_statespace: D22 (measurement feedthrough of u) must be zero")
        return cls(A, B[:, :n_w], B[:, n_w:], C[:n_z], C[n_z:], D[:n_z, :n_w], D[:n_z, n_w:], D[n_z:, :n_w],
                   name=name)


def plant_from_arrays(arrays: dict, name: str = "") -> Plant:
    """A `Plant` from a mapping with the COMPleib keys ``A, B1, B, C1, C, D11, D12, D21`` (B, C: control, measurement)."""
    missing = [k for k in ("A", "B1", "B", "C1", "C", "D11", "D12", "D21") if k not in arrays]
    if missing:
        raise ValueError(f"plant {name!r}: missing matrices {missing}")
    return Plant(A=arrays["A"], B1=arrays["B1"], B2=arrays["B"], C1=arrays["C1"], C2=arrays["C"],
                 D11=arrays["D11"], D12=arrays["D12"], D21=arrays["D21"], name=name)
