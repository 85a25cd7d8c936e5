"""The active-set phase: trust-region Newton on the face of the active spectral constraints.

The interior point of `jflex.design` ends near a KKT point of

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
  (`jflex.design.derivatives`) plus nu_i times the second
  derivatives of the active eigenvalues (second-order perturbation theory of a
  simple eigenvalue in the closed loop's eigen basis, the same
  eigendecomposition as J's), with the least-squares multipliers nu;
- the step is the exact trust-region step (`jflex.linalg`) of the
  reduced model Z^T (.) Z, Z an orthonormal basis of the null space of the
  constraints' Jacobian;
- each trial point is projected back onto the face by least-norm Newton steps
  on the constraints (first derivatives), to ``FACE_TARGET`` inside them, and is
  kept if every constraint holds (all eigenvalues, not only the tracked ones)
  and J falls by at least a tenth of the predicted decrease.

Where the eigenvalue on the margin is about to coalesce with another (paper
problem (1, 3): a conjugate pair at -0.01 with imaginary part 2e-6), Re lambda
is not smooth and the method stalls; the margin is then held on the pair as a
cluster (`PAIR_CONSTRAINTS`: the trace and determinant of A_c on the pair's
invariant subspace, smooth through the coalescence).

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

from ..linalg import trust_region_step
from ._ltr import LTRProblem, _check_gain, closed_loop
from ._ltr_derivatives import EigenFactor, derivatives, eigen_factor

#: The constraints the phase can hold as equalities, in their fixed order: the margin on the rightmost
#: eigenvalue, or on the rightmost pair as a cluster (`PAIR_CONSTRAINTS`), and the pole-magnitude bound
#: on the largest eigenvalue, or on the largest pair as a cluster (`FAST_PAIR_CONSTRAINTS`).
CONSTRAINTS = ("margin", "pair_sum", "pair_product", "pole_magnitude", "fast_pair_product", "fast_pair_q")

#: The margin on the two rightmost eigenvalues lambda_1, lambda_2 as a cluster, s = lambda_1 + lambda_2 and
#: p = lambda_1 lambda_2 (smooth in G where the two coalesce, unlike Re lambda_1): both lie at or left of
#: -margin iff c_sum = s / 2 + margin <= 0 and c_product = -q(-margin) / margin^2 <= 0, with
#: q(z) = z^2 - s z + p = (z - lambda_1)(z - lambda_2). (Complex pair: c_product < 0 whenever c_sum < 0 or the
#: pair is not real; two real eigenvalues: the vertex and q at -margin.)
PAIR_CONSTRAINTS = ("pair_sum", "pair_product")

#: The bound on the two eigenvalues of largest magnitude as a cluster (s, p as above): by the Jury
#: (Schur-Cohn) test of z^2 - s z + p, both lie in |z| <= bound iff c_fast_product = (p - bound^2) / bound^2
#: <= 0 and c_fast_q = (bound |s| - bound^2 - p) / bound^2 <= 0 (the latter, with s < 0, is q(-bound) >= 0).
#: Smooth where the pair coalesces into a double real pole on the bound (|s| is smooth: s ~ -2 bound).
FAST_PAIR_CONSTRAINTS = ("fast_pair_product", "fast_pair_q")

#: The constraints held on the largest eigenvalue(s): the bound, in either form.
BOUND_CONSTRAINTS = ("pole_magnitude",) + FAST_PAIR_CONSTRAINTS

#: Each constraint held on one eigenvalue, with the cluster form that replaces it where that eigenvalue
#: is about to coalesce with another.
CLUSTER_FORMS = (("margin", PAIR_CONSTRAINTS), ("pole_magnitude", FAST_PAIR_CONSTRAINTS))
SINGLE_CONSTRAINTS = tuple(single for single, _ in CLUSTER_FORMS)

#: The constraints of `face_newton` unless told.
DEFAULT_ACTIVE = ("margin", "pole_magnitude")

#: Newton steps on the invariant-subspace equation of a pair (from the subspace at the point
#: itself: exact first and second derivatives there, values converged to rounding nearby).
PAIR_SUBSPACE_STEPS = 4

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


def _pair_order(lam, cluster):
    """Eigenvalue indices, the cluster's pair first: by real part ("slow") or by magnitude ("fast")."""
    return jnp.argsort(-jnp.real(lam) if cluster == "slow" else -jnp.abs(lam))


def eigenvalue_conditions(factor: EigenFactor) -> Float[Array, " n"]:
    """Condition number |w_k| |v_k| / |v_k^H w_k| of every eigenvalue (large where two are about to coalesce)."""
    return jnp.linalg.norm(factor.V, axis=0) * jnp.linalg.norm(factor.Vinv, axis=1)


def is_closed_pair(lam, cluster: str) -> bool:
    """Whether the cluster's two eigenvalues (`_pair_order`) are a conjugate pair or two real ones (concrete lam).

    Only then is the pair's invariant subspace real and its cluster constraints defined.
    """
    lam = np.asarray(lam)
    l1, l2 = lam[np.asarray(_pair_order(lam, cluster))[:2]]
    return bool((l1.imag == 0 and l2.imag == 0) or l1 == np.conj(l2))


def _pair_basis(factor: EigenFactor, cluster: str = "slow"):
    """An orthogonal U whose first two columns span the invariant subspace of a pair of eigenvalues.

    The pair: the two rightmost eigenvalues (``cluster="slow"``) or the two of largest magnitude
    ("fast"). The range of the pair's spectral projector W[:, pair] W^-1[pair, :] (real for a conjugate
    pair or two real eigenvalues). Near a coalescence the projector loses about log10(condition) digits
    to cancellation; `pair_invariants` refines the subspace.
    """
    idx = _pair_order(factor.lam, cluster)[:2]
    P = jnp.real(factor.V[:, idx] @ factor.Vinv[idx, :])
    U1 = jnp.linalg.svd(P)[0][:, :2]
    return jnp.linalg.qr(U1, mode="complete")[0]


def pair_invariants(A_c: Float[Array, "n n"], U: Float[Array, "n n"]) -> Float[Array, " 2"]:
    """(s, p): trace and determinant of A_c on its invariant subspace near span U[:, :2].

    In the basis U, T = U^T A_c U; the invariant subspace is span(U1 + U2 X) with X solving the Riccati
    equation T21 + T22 X - X T11 - X T12 X = 0 (`PAIR_SUBSPACE_STEPS` Newton steps from X = 0), and
    A_c acts on it as M = T11 + T12 X. Smooth in A_c (differentiable by JAX to any order) while the pair
    stays apart from the other eigenvalues, whether or not its two eigenvalues coalesce.
    """
    T = U.T @ A_c @ U
    T11, T12, T21, T22 = T[:2, :2], T[:2, 2:], T[2:, :2], T[2:, 2:]
    k = T22.shape[0]
    X = jnp.zeros((k, 2), T.dtype)
    for _ in range(PAIR_SUBSPACE_STEPS):
        F = T21 + T22 @ X - X @ T11 - X @ T12 @ X
        op = jnp.kron(T22 - X @ T12, jnp.eye(2)) - jnp.kron(jnp.eye(k), (T11 + T12 @ X).T)
        X = X + jnp.linalg.solve(op, -F.ravel()).reshape(k, 2)
    M = T11 + T12 @ X
    return jnp.stack([jnp.trace(M), jnp.linalg.det(M)])


def _pair_scale(margin):
    return margin * margin if margin > 0 else 1.0


def margin_pair_constraints(s, p, margin):
    """(c_sum, c_product) of `PAIR_CONSTRAINTS`: both roots of z^2 - s z + p have Re z <= -margin iff both <= 0."""
    return s / 2 + margin, -(margin * margin + s * margin + p) / _pair_scale(margin)


def bound_pair_constraints(s, p, bound):
    """(c_fast_product, c_fast_q) of `FAST_PAIR_CONSTRAINTS`: both roots of z^2 - s z + p (real s, p) lie in
    |z| <= bound iff both <= 0 (the Jury test)."""
    b2 = bound * bound
    return (p - b2) / b2, (bound * jnp.abs(s) - b2 - p) / b2


def _cluster_values(problem, G, U, margin, bound, names):
    """The cluster constraints ``names`` (all of one cluster, the pair spanning U[:, :2]) at G."""
    s, p = pair_invariants(closed_loop(problem, G), U)
    if names[0] in PAIR_CONSTRAINTS:
        c = dict(zip(PAIR_CONSTRAINTS, margin_pair_constraints(s, p, margin)))
    else:
        c = dict(zip(FAST_PAIR_CONSTRAINTS, bound_pair_constraints(s, p, bound)))
    return jnp.stack([c[name] for name in names])


def _clusters(active):
    """((cluster, names in it), ...) of the cluster constraints in ``active``."""
    out = []
    for cluster, group in (("slow", PAIR_CONSTRAINTS), ("fast", FAST_PAIR_CONSTRAINTS)):
        names = tuple(name for name in active if name in group)
        if names:
            out.append((cluster, names))
    return out


def constraint_values(problem: LTRProblem, G, margin, bound, active: tuple[str, ...]) -> Float[Array, " k"]:
    """c_i(G) of the names in ``active``, over all eigenvalues (``bound`` may be None if not active).

    The cluster constraints are those of the two rightmost eigenvalues (`PAIR_CONSTRAINTS`) and of the
    two largest (`FAST_PAIR_CONSTRAINTS`).
    """
    factor = eigen_factor(closed_loop(problem, G))
    lam = factor.lam
    cluster_c = {}
    for cluster, names in _clusters(active):
        cluster_c.update(zip(names, _cluster_values(problem, G, _pair_basis(factor, cluster), margin, bound, names)))
    out = []
    for name in active:
        if name == "margin":
            out.append(jnp.max(jnp.real(lam)) + margin)
        elif name in cluster_c:
            out.append(cluster_c[name])
        else:
            out.append((jnp.max(jnp.abs(lam)) - bound) / bound)
    return jnp.stack(out)


def _feasible(problem, G, margin, bound, active):
    """Every constraint holds: the active ones (`constraint_values`), the margin and the bound on all eigenvalues.

    With a cluster's constraints active, the test of its two eigenvalues is theirs (near a coalescence the
    computed eigenvalues of the pair carry errors of order sqrt(eps |A_c|)).
    """
    lam = jnp.linalg.eigvals(closed_loop(problem, G))
    # The active constraints and both constraints of each active cluster, in one evaluation.
    held = set(active)
    for _, cluster in CLUSTER_FORMS:
        if held & set(cluster):
            held |= set(cluster)
    ok = jnp.all(constraint_values(problem, G, margin, bound, tuple(n for n in CONSTRAINTS if n in held)) <= 0)
    ok = ok & jnp.all(jnp.isfinite(G))
    re, rad = jnp.sort(jnp.real(lam)), jnp.sort(jnp.abs(lam))
    ok = ok & (re[-3 if held & set(PAIR_CONSTRAINTS) else -1] < -margin)
    if held & set(FAST_PAIR_CONSTRAINTS):
        ok = ok & (rad[-3] <= bound)
    elif bound is not None:
        ok = ok & (rad[-1] <= bound)
    return ok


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
        `FaceConstraints` (c_m = Re lambda_m + margin, c_f = (|lambda_f| - bound) / bound, and the
        clusters' constraints (`PAIR_CONSTRAINTS`, `FAST_PAIR_CONSTRAINTS`), differentiated by JAX
        through `pair_invariants`).
    """
    lam = factor.lam
    beta, gamma = _eigen_pieces(problem, factor)
    km, kf = _tracked(lam)
    s = G.ravel()
    k_all = s.shape[0]
    cluster_parts = {}
    for cluster, names in _clusters(active):
        U = jax.lax.stop_gradient(_pair_basis(factor, cluster))

        def cluster_c(G, U=U, names=names):
            return _cluster_values(problem, G, U, margin, bound, names)

        vals = cluster_c(G)
        grads_c = jax.jacfwd(cluster_c)(G).reshape(len(names), -1)
        hess_c = jax.hessian(cluster_c)(G).reshape(len(names), k_all, k_all) if second else None
        for i, name in enumerate(names):
            cluster_parts[name] = (vals[i], grads_c[i], None if hess_c is None else hess_c[i])
    values, grads, hessians = [], [], []
    for name in active:
        if name in cluster_parts:
            value, grad, hess = cluster_parts[name]
            values.append(value)
            grads.append(grad)
            hessians.append(hess)
        elif name == "margin":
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
    if second and hessians:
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


#: The face stationarity at which `face_newton` stops (a tenth of `jflex.design.KKT_TOLERANCE`).
FACE_TOLERANCE = 1e-7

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
        feasible = _feasible(problem, trial, margin, bound, active)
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
    cond = eigenvalue_conditions(factor)
    km, kf = _tracked(factor.lam)
    return {name: float(cond[kf if name in BOUND_CONSTRAINTS else km]) for name in active}


def face_newton(
    problem: LTRProblem,
    G: Float[ArrayLike, "p q"],
    *,
    margin: float = 0.01,
    max_pole_magnitude: float | None = None,
    active: tuple[str, ...] = DEFAULT_ACTIVE,
    max_iterations: int = ACTIVE_SET_MAX_ITERATIONS,
    tol: float = FACE_TOLERANCE,
) -> FaceResult:
    """Trust-region Newton on the face where the ``active`` constraints hold with equality (module docstring).

    Arguments:
        problem: the `LTRProblem`.
        G: a feasible gain near the face (it is first projected onto it).
        margin: the stability margin (c_m = alpha(A_c) + margin).
        max_pole_magnitude: the bound of c_f = (max |lambda| - bound) / bound; required if
            "pole_magnitude" is active.
        active: the constraints held as equalities, a non-empty subset of `CONSTRAINTS` (the margin
            either on the rightmost eigenvalue, "margin", or on the rightmost pair, `PAIR_CONSTRAINTS`;
            the bound on the largest eigenvalue, "pole_magnitude", or on the largest pair,
            `FAST_PAIR_CONSTRAINTS`).
        max_iterations: iteration limit (traced: a new limit does not recompile).
        tol: the face stationarity at which to stop (relative, as `jflex.kkt_residual`).

    Returns:
        A `FaceResult`. Compiled once per problem shape, active set, margin, bound and tol (the
        last three static); not vmap-compatible as a whole (the dict of multipliers, host checks),
        its loop `_face_newton_loop` is.
    """
    t0 = time.perf_counter()
    G = _check_gain(problem, G)
    mixed = ("margin" in active and set(active) & set(PAIR_CONSTRAINTS)) or (
        "pole_magnitude" in active and set(active) & set(FAST_PAIR_CONSTRAINTS))
    if not active or not set(active) <= set(CONSTRAINTS) or mixed:
        raise ValueError(f"active must be a non-empty subset of {CONSTRAINTS}, without both 'margin' and a pair "
                         f"constraint or both 'pole_magnitude' and a fast pair constraint, got {active!r}")
    active = tuple(name for name in CONSTRAINTS if name in active)
    ev = np.linalg.eigvals(np.asarray(closed_loop(problem, G)))
    for cluster, _ in _clusters(active):
        if not is_closed_pair(ev, cluster):
            l1, l2 = ev[np.asarray(_pair_order(ev, cluster))[:2]]
            which = "rightmost" if cluster == "slow" else "largest"
            raise ValueError(f"the pair constraints need the two {which} eigenvalues to be a conjugate pair or "
                             f"two real ones, got {l1:.6g} and {l2:.6g}")
    if set(active) & set(BOUND_CONSTRAINTS) and max_pole_magnitude is None:
        raise ValueError("a pole-magnitude constraint is active but max_pole_magnitude is None")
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
