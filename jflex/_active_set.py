"""The active-set phase: trust-region Newton on the face of the active spectral constraints.

The interior point of `jflex._optimise` ends near a KKT point of

    minimise J(G)  s.t.  c_m(G) = alpha(A_c) + margin <= 0,
                         c_f(G) = (max |lambda(A_c)| - bound) / bound <= 0,

but not on it: at the smallest barrier weights its quadratic model of the
barrier no longer predicts it, and the trust region collapses (paper problem
(2, 2) with bound 1000: relative KKT residual 2.1e-4). At that end point both
constraints are active, each held by one simple eigenvalue (or conjugate
pair). This phase treats the active constraints as equalities and minimises J
on that face,

    minimise J(G)  s.t.  c_i(G) = 0  (i active),

by trust-region Newton steps in the face's tangent space, in coordinates
relative to G (G' = G o (1 + x)):

- the Hessian is that of the Lagrangian, J's closed form
  (`jflex._ltr_derivatives.derivatives`) plus nu_i times the second
  derivatives of the active eigenvalues (second-order perturbation theory of a
  simple eigenvalue in the closed loop's eigen basis, the same
  eigendecomposition as J's), with the least-squares multipliers nu;
- the step is the exact trust-region step (`jflex._trust_region`) of the
  reduced model Z^T (.) Z, Z an orthonormal basis of the null space of the
  constraints' Jacobian;
- each trial point is projected back onto the face by least-norm Newton steps
  on the constraints (first derivatives), to ``FACE_TARGET`` inside them, and is
  kept if every constraint holds (all eigenvalues, not only the tracked ones)
  and J falls by at least a tenth of the predicted decrease.

The phase stops where the face is stationary to the requested tolerance with
multipliers nu >= 0 (a KKT point of the inequality problem), when the trust
region collapses, or at the iteration limit. Whether the result is a KKT point
is then decided by `jflex.kkt_residual`, which differentiates J and the
constraints by autodiff (independently of the closed forms used here).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Complex, Float

from ._compensator import LTRProblem, _check_gain, closed_loop
from ._ltr_derivatives import EigenFactor, derivatives, eigen_factor
from ._trust_region import trust_region_step

#: The constraints the phase can hold as equalities, in their fixed order.
CONSTRAINTS = ("margin", "pole_magnitude")

#: Where the projection puts each active constraint: c_i = -1e-10 (1 / time for the margin,
#: relative for the bound), inside the feasibility tests of `jflex.design_compensator` (1e-9 relative).
FACE_TARGET = -1e-10

#: Newton steps of one projection onto the face.
PROJECTION_STEPS = 6

#: Iteration budget of the phase in `jflex.design_compensator`. Paper problem (2, 2), bound 1000:
#: the face stationary to 1e-7 after about 3300 iterations (README).
ACTIVE_SET_MAX_ITERATIONS = 8000


class FaceConstraints(NamedTuple):
    """The active constraints at one point, in the relative coordinates x of G' = G o (1 + x).

    Attributes:
        values: c_i (k,).
        jacobian: columns G o grad c_i, shape (p q, k).
        hessians: G o Hess c_i o G, shape (k, p q, p q).
    """

    values: Float[Array, " k"]
    jacobian: Float[Array, "pq k"]
    hessians: Float[Array, "k pq pq"]


def _eigen_pieces(problem: LTRProblem, factor: EigenFactor):
    """beta = W^-1 B~ and gamma = C~ W: the derivative of lambda_k along dG = E is -(beta E gamma)_kk."""
    return factor.Vinv @ problem.B_aug, problem.C_aug @ factor.V


def eigenvalue_derivatives(
    lam: Complex[Array, " n"], beta: Complex[Array, "n p"], gamma: Complex[Array, "q n"], k
) -> tuple[Complex[Array, " pq"], Complex[Array, "pq pq"]]:
    """First and second derivatives of a simple eigenvalue lambda_k of A~ - B~ G C~ with respect to G.

    With dA_c = -B~ E C~ and the eigen basis A_c = W diag(lambda) W^-1:

        d lambda_k = -(beta E gamma)_kk,
        d2 lambda_k = 2 sum_{j != k} (beta E gamma)_kj (beta E gamma)_jk / (lambda_k - lambda_j).

    Arguments:
        lam: the eigenvalues.
        beta, gamma: `W^-1 B~` and `C~ W`.
        k: the index of a simple eigenvalue (may be traced).

    Returns:
        (gradient, Hessian), complex, over the row-major vec of G.
    """
    n = lam.shape[0]
    gradient = -(beta[k][:, None] * gamma[:, k][None, :]).ravel()
    others = jnp.arange(n) != k
    w = jnp.where(others, 1.0 / jnp.where(others, lam[k] - lam, 1.0), 0.0)
    X = (beta[k][None, :, None] * gamma.T[:, None, :]).reshape(n, -1)  # X_j[ab] = beta_ka gamma_bj
    Y = (beta[:, :, None] * gamma[:, k][None, None, :]).reshape(n, -1)  # Y_j[cd] = beta_jc gamma_dk
    H = X.T @ (w[:, None] * Y)
    return gradient, H + H.T


def _tracked(lam):
    """Indices of the rightmost eigenvalue and of the largest in magnitude (upper one of a pair)."""
    km = jnp.argmax(jnp.real(lam) + 1e-12 * jnp.imag(lam))
    kf = jnp.argmax(jnp.abs(lam) + 1e-12 * jnp.imag(lam))
    return km, kf


def constraint_values(problem: LTRProblem, G, margin, bound, active: tuple[str, ...]) -> Float[Array, " k"]:
    """c_i(G) of the names in ``active``, over all eigenvalues (``bound`` may be None if not active)."""
    lam = jnp.linalg.eigvals(closed_loop(problem, G))
    out = []
    for name in active:
        if name == "margin":
            out.append(jnp.max(jnp.real(lam)) + margin)
        else:
            out.append((jnp.max(jnp.abs(lam)) - bound) / bound)
    return jnp.stack(out)


def face_constraints(
    problem: LTRProblem, G, factor: EigenFactor, margin, bound, active: tuple[str, ...], *, second: bool = True
) -> FaceConstraints:
    """The active constraints at G with their derivatives in relative coordinates (`FaceConstraints`).

    Arguments:
        problem: the `LTRProblem`.
        G: the gain [N P_w].
        factor: `eigen_factor(closed_loop(problem, G))`.
        margin, bound: the stability margin and the pole-magnitude bound (None if not active).
        active: names from `CONSTRAINTS`, in that order.
        second: also the Hessians (zeros otherwise).

    Returns:
        `FaceConstraints` (c_m = Re lambda_m + margin, c_f = (|lambda_f| - bound) / bound).
    """
    lam = factor.lam
    beta, gamma = _eigen_pieces(problem, factor)
    km, kf = _tracked(lam)
    s = G.ravel()
    k_all = s.shape[0]
    values, grads, hessians = [], [], []
    for name in active:
        if name == "margin":
            g, H = eigenvalue_derivatives(lam, beta, gamma, km)
            values.append(jnp.real(lam[km]) + margin)
            grads.append(jnp.real(g))
            hessians.append(jnp.real(H))
        else:
            g, H = eigenvalue_derivatives(lam, beta, gamma, kf)
            r = jnp.abs(lam[kf])
            d1 = jnp.real(jnp.conj(lam[kf]) * g) / r
            d2 = (jnp.real(jnp.outer(jnp.conj(g), g)) + jnp.real(jnp.conj(lam[kf]) * H)) / r - jnp.outer(d1, d1) / r
            values.append((r - bound) / bound)
            grads.append(d1 / bound)
            hessians.append(d2 / bound)
    jac = jnp.stack([s * g for g in grads], axis=1)
    if second:
        hess = jnp.stack([s[:, None] * H * s[None, :] for H in hessians])
    else:
        hess = jnp.zeros((len(active), k_all, k_all))
    return FaceConstraints(jnp.stack(values), jac, hess)


def project_onto_face(problem: LTRProblem, G, margin, bound, active: tuple[str, ...], *, steps: int = PROJECTION_STEPS):
    """Least-norm Newton steps (relative coordinates) from G onto c_i = `FACE_TARGET`, i active.

    Returns:
        (the projected G, the largest |c_i - FACE_TARGET| after the last step).
    """

    def body(_, G):
        c = face_constraints(problem, G, eigen_factor(closed_loop(problem, G)), margin, bound, active, second=False)
        A = c.jacobian
        dx = -A @ jnp.linalg.solve(A.T @ A, c.values - FACE_TARGET)
        return G * (1.0 + dx.reshape(G.shape))

    G = jax.lax.fori_loop(0, steps, body, G)
    return G, jnp.max(jnp.abs(constraint_values(problem, G, margin, bound, active) - FACE_TARGET))


class _FacePoint(eqx.Module):
    G: Array
    J: Array
    gx: Array  # G o grad J
    Hx: Array  # G o Hess J o G
    cons: FaceConstraints


def _face_point(problem, G, margin, bound, active, skip_fallback=False):
    factor = eigen_factor(closed_loop(problem, G))
    J, g, H = derivatives(problem, G, (("cost", 0.0),), factor=factor, skip_fallback=skip_fallback)[0]
    s = G.ravel()
    return _FacePoint(G, J, s * g.ravel(), s[:, None] * H * s[None, :],
                      face_constraints(problem, G, factor, margin, bound, active))


class _Reduced(NamedTuple):
    nu: Array  # least-squares multipliers
    Z: Array  # orthonormal basis of the tangent space
    g: Array  # reduced gradient
    H: Array  # reduced Hessian of the Lagrangian
    stationarity: Array  # |G o (grad J + sum nu_i grad c_i)| / J


def _reduce(pt: _FacePoint) -> _Reduced:
    A = pt.cons.jacobian
    k = A.shape[1]
    nu = jnp.linalg.lstsq(A, -pt.gx)[0]
    HL = pt.Hx + jnp.einsum("i,ijk->jk", nu, pt.cons.hessians)
    Z = jnp.linalg.qr(A, mode="complete")[0][:, k:]
    gL = pt.gx + A @ nu
    return _Reduced(nu, Z, Z.T @ gL, Z.T @ HL @ Z, jnp.linalg.norm(gL) / pt.J)


class _FaceState(eqx.Module):
    point: _FacePoint
    radius: Array
    iterations: Array
    accepted: Array
    done: Array
    stalled: Array


#: The trust radius (relative coordinates) of the first step, and below which the region has collapsed.
INITIAL_RADIUS = 1e-2
MIN_RADIUS = 1e-13


@eqx.filter_jit
def _face_newton_loop(problem, G0, margin, bound, max_iterations, tol, active: tuple[str, ...]):
    G0, _ = project_onto_face(problem, G0, margin, bound, active)
    point0 = _face_point(problem, G0, margin, bound, active)

    def converged(pt):
        red = _reduce(pt)
        return (red.stationarity <= tol) & jnp.all(red.nu >= 0)

    def cond(st):
        return (~st.done) & (st.iterations < max_iterations)

    def body(st):
        pt = st.point
        red = _reduce(pt)
        y = trust_region_step(red.g, red.H, st.radius)
        predicted = -(red.g @ y + 0.5 * y @ red.H @ y)
        trial, _ = project_onto_face(problem, pt.G * (1.0 + (red.Z @ y).reshape(pt.G.shape)), margin, bound, active)
        c_all = constraint_values(problem, trial, margin, bound, active)
        lam = jnp.linalg.eigvals(closed_loop(problem, trial))
        feasible = jnp.all(c_all <= 0) & (jnp.max(jnp.real(lam)) < -margin) & jnp.all(jnp.isfinite(trial))
        if bound is not None:
            feasible = feasible & (jnp.max(jnp.abs(lam)) <= bound)
        new = _face_point(problem, trial, margin, bound, active, skip_fallback=~feasible)
        ratio = jnp.where(predicted > 0, (pt.J - new.J) / predicted, -1.0)
        accept = feasible & jnp.isfinite(new.J) & (new.J > 0) & (ratio > 0.1)
        grow = accept & (ratio > 0.75) & (jnp.linalg.norm(y) > 0.8 * st.radius)
        radius = jnp.where(accept, jnp.where(grow, 2.0 * st.radius, st.radius), 0.25 * st.radius)
        point = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new, pt)
        stalled = radius < MIN_RADIUS
        return _FaceState(point, radius, st.iterations + 1, st.accepted + accept,
                          converged(point) | stalled, stalled)

    st = _FaceState(point0, jnp.asarray(INITIAL_RADIUS), jnp.asarray(0), jnp.asarray(0), converged(point0),
                    jnp.asarray(False))
    st = jax.lax.while_loop(cond, body, st)
    red = _reduce(st.point)
    return st, red


class FaceResult(NamedTuple):
    """Result of `face_newton`.

    Attributes:
        G: the end point (on the face, `FACE_TARGET` inside each active constraint).
        cost: J(G) (closed form, eigen basis).
        stationarity: |G o (grad J + sum nu_i grad c_i)| / J with the least-squares nu.
        multipliers: {name: nu_i}.
        iterations: trust-region iterations; accepted: steps kept.
        converged: stationarity <= tol with every nu_i >= 0.
        stalled: the trust region collapsed.
        eigenvalue_condition: {name: the condition number |w_k| |v_k| / |v_k^H w_k| of the eigenvalue
            that carries the constraint, at G}. Large (say > 1e4) where two eigenvalues are about to
            coalesce: the constraint is then not smooth and the face method stalls.
        wall_time_s: wall-clock time, compilation included.
    """

    G: Array
    cost: float
    stationarity: float
    multipliers: dict
    iterations: int
    accepted: int
    converged: bool
    stalled: bool
    eigenvalue_condition: dict
    wall_time_s: float


def _eigenvalue_conditions(problem, G, active):
    factor = eigen_factor(closed_loop(problem, G))
    cond = jnp.linalg.norm(factor.V, axis=0) * jnp.linalg.norm(factor.Vinv, axis=1)
    km, kf = _tracked(factor.lam)
    return {name: float(cond[km if name == "margin" else kf]) for name in active}


def face_newton(
    problem: LTRProblem,
    G: Float[ArrayLike, "p q"],
    *,
    margin: float = 0.01,
    max_pole_magnitude: float | None = None,
    active: tuple[str, ...] = CONSTRAINTS,
    max_iterations: int = ACTIVE_SET_MAX_ITERATIONS,
    tol: float = 1e-7,
) -> FaceResult:
    """Trust-region Newton on the face where the ``active`` constraints hold with equality (module docstring).

    Arguments:
        problem: the `LTRProblem`.
        G: a feasible gain near the face (it is first projected onto it).
        margin: the stability margin (c_m = alpha(A_c) + margin).
        max_pole_magnitude: the bound of c_f = (max |lambda| - bound) / bound; required if
            "pole_magnitude" is active.
        active: the constraints held as equalities, a non-empty subset of `CONSTRAINTS`.
        max_iterations: iteration limit (traced: a new limit does not recompile).
        tol: the face stationarity at which to stop (relative, as `jflex.kkt_residual`).

    Returns:
        A `FaceResult`. Compiled once per problem shape and active set; not vmap-compatible
        as a whole (the dict of multipliers), its loop `_face_newton_loop` is.
    """
    t0 = time.perf_counter()
    G = _check_gain(problem, G)
    active = tuple(name for name in CONSTRAINTS if name in active)
    if not active or len(active) != len(set(active) & set(CONSTRAINTS)):
        raise ValueError(f"active must be a non-empty subset of {CONSTRAINTS}, got {active!r}")
    if "pole_magnitude" in active and max_pole_magnitude is None:
        raise ValueError("the pole_magnitude constraint is active but max_pole_magnitude is None")
    if not margin >= 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    bound = None if max_pole_magnitude is None else float(max_pole_magnitude)
    st, red = _face_newton_loop(problem, G, float(margin), bound, jnp.asarray(int(max_iterations)), float(tol), active)
    nu = np.asarray(red.nu)
    converged = bool(red.stationarity <= tol) and bool(np.all(nu >= 0))
    return FaceResult(
        G=st.point.G, cost=float(st.point.J), stationarity=float(red.stationarity),
        multipliers=dict(zip(active, nu.tolist())), iterations=int(st.iterations), accepted=int(st.accepted),
        converged=converged, stalled=bool(st.stalled),
        eigenvalue_condition=_eigenvalue_conditions(problem, st.point.G, active), wall_time_s=time.perf_counter() - t0,
    )
