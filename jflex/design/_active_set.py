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
  (`jflex.design.derivatives.derivatives`) plus nu_i times the second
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

The constraints are the objects of `jflex.design` (`StabilityMargin`, `PoleBound` and their
cluster forms, keyed by the names of `CONSTRAINTS`); `FaceNewton` is the method behind the solver
interface of `jflex.design.iterative_solve` (one compiled while loop), with the acceptance and
radius update `FACE_UPDATE` of the trust-region update the interior point shares; `face_newton`
is its function form; the rounds around it are `jflex.design.ActiveSet`.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..linalg import TrustRegionUpdate, trust_region_step
from ._iterate import AbstractDesignSolver, SolverOutcome, iterative_solve
from ._constraints import (
    BOUND_CONSTRAINTS,
    CLUSTER_FORMS,
    CONSTRAINTS,
    FAST_PAIR_CONSTRAINTS,
    PAIR_CONSTRAINTS,
    SINGLE_CONSTRAINTS,
    SpectralConstraints,
    _pair_basis,
    _pair_order,
    _tracked,
    bound_pair_constraints,
    eigenvalue_conditions,
    eigenvalue_derivatives,
    is_closed_pair,
    make_constraint,
    margin_pair_constraints,
    pair_invariants,
)
from ._ltr import LTRProblem, _check_gain, closed_loop
from ._ltr_derivatives import EigenFactor, derivatives, eigen_factor

__all__ = ["BOUND_CONSTRAINTS", "CLUSTER_FORMS", "CONSTRAINTS", "FAST_PAIR_CONSTRAINTS", "PAIR_CONSTRAINTS",
           "SINGLE_CONSTRAINTS", "bound_pair_constraints", "eigenvalue_conditions", "eigenvalue_derivatives",
           "is_closed_pair", "margin_pair_constraints", "pair_invariants"]

#: The constraints of `face_newton` unless told.
DEFAULT_ACTIVE = ("margin", "pole_magnitude")

#: Where the projection puts each active constraint: c_i = -1e-10 (1 / time for the margin,
#: relative for the bound), inside the feasibility tests of `jflex.design_compensator` (1e-9 relative).
FACE_TARGET = -1e-10

#: Newton steps of one projection onto the face.
PROJECTION_STEPS = 6

#: Iteration budget of the phase in `jflex.design_compensator` (the paper problems' faces need a few
#: thousand steps, docs/compensator.md).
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


def _objects(active, margin, bound):
    return [make_constraint(name, margin, bound) for name in active]


def _cluster_values(problem, G, U, margin, bound, names):
    """The cluster constraints ``names`` (all of one cluster, the pair spanning U[:, :2]) at G."""
    s, p = pair_invariants(closed_loop(problem, G), U)
    return jnp.stack([c.from_invariants(s, p) for c in _objects(names, margin, bound)])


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
    two largest (`FAST_PAIR_CONSTRAINTS`); the others are `of_eigenvalues` of their objects.
    """
    factor = eigen_factor(closed_loop(problem, G))
    lam = factor.lam
    cluster_c = {}
    for cluster, names in _clusters(active):
        cluster_c.update(zip(names, _cluster_values(problem, G, _pair_basis(factor, cluster), margin, bound, names)))
    return jnp.stack([cluster_c[c.name] if c.name in cluster_c else c.of_eigenvalues(lam)
                      for c in _objects(active, margin, bound)])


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
    return ok & SpectralConstraints(margin, bound).is_feasible_beside_pairs(
        lam, bool(held & set(PAIR_CONSTRAINTS)), bool(held & set(FAST_PAIR_CONSTRAINTS)))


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
        `FaceConstraints`: the single-eigenvalue constraints by their ``face_parts`` (eigenvalue
        perturbation theory), the clusters' constraints differentiated by JAX through `pair_invariants`.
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
    for c in _objects(active, margin, bound):
        value, grad, hess = cluster_parts[c.name] if c.name in cluster_parts else c.face_parts(lam, beta, gamma, km, kf)
        values.append(value)
        grads.append(grad)
        hessians.append(hess)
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


def face_point(problem, G, margin, bound, active, skip_fallback=False):
    """The face method's view of G: J with its gradient and Hessian in relative coordinates (G o .) and the
    active constraints' values, Jacobian and Hessians (`face_constraints`).

    Arguments:
        problem: the `LTRProblem`.
        G: the gain.
        margin, bound: the spectral constraints.
        active: the names of the active constraints (`jflex.design.constraints.CONSTRAINT_TYPES`).
        skip_fallback: as in `jflex.design.derivatives.derivatives`.
    """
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


def reduce_to_face(pt: _FacePoint) -> _Reduced:
    """The least-squares multipliers nu at a `face_point` and the Lagrangian's gradient and Hessian reduced
    to the tangent space of the active constraints (the basis Z of the null space of their Jacobian)."""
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
    fresh: Array  # the start not yet projected and evaluated: the first step does it (see init)


#: The face stationarity at which `face_newton` stops (a tenth of `jflex.design.KKT_TOLERANCE`).
FACE_TOLERANCE = 1e-7

#: The trust radius (relative coordinates) of the first step, and below which the region has collapsed.
INITIAL_RADIUS = 1e-2
MIN_RADIUS = 1e-13


#: The face method's acceptance and radius update: accept at ratio > 0.1 (and a feasible trial point),
#: else shrink to a quarter; double above 0.75 with the step at more than 0.8 of the radius.
FACE_UPDATE = TrustRegionUpdate(accept_ratio=0.1, shrink_ratio=0.1, shrink=0.25, shrink_to_step=False,
                                grow_ratio=0.75, grow_fraction=0.8, max_radius=float("inf"), noise=0.0)


class FaceObjective(eqx.Module):
    """J on the face of the ``active`` constraints of one problem (margin, bound: Python floats)."""

    problem: LTRProblem
    margin: float
    bound: float | None
    active: tuple = eqx.field(static=True)


def _converged(pt, tol):
    red = reduce_to_face(pt)
    return (red.stationarity <= tol) & jnp.all(red.nu >= 0)


class FaceNewton(AbstractDesignSolver):
    """Trust-region Newton on the face of the active constraints (module docstring).

    Fields:
        max_iterations: iteration limit.
        tol: the face stationarity at which to stop (relative, as `jflex.kkt_residual`).
        initial_radius: the trust radius of the first step (relative coordinates).
        min_radius: below it the region has collapsed (the run stops, ``stalled``).
        update: the acceptance and radius update (`jflex.linalg.TrustRegionUpdate`).

    Unlike `jflex.design.BarrierNewton`, the face method keeps the Kronecker fallback of J's derivatives in
    its compiled loop: it accepts a trial point on J itself, which is the fallback's where the eigen basis
    is not accurate (near a coalescing pair, where the faces run), so the fallback cannot wait for the host.
    """

    max_iterations: Any = ACTIVE_SET_MAX_ITERATIONS
    tol: float = FACE_TOLERANCE
    initial_radius: float = INITIAL_RADIUS
    min_radius: float = MIN_RADIUS
    update: TrustRegionUpdate = FACE_UPDATE
    driver: ClassVar[str] = "while"
    name: ClassVar[str] = "face-newton"

    def __check_init__(self):
        if isinstance(self.max_iterations, (int, np.integer)) and self.max_iterations < 0:
            raise ValueError(f"max_iterations must be >= 0, got {self.max_iterations}")
        if isinstance(self.tol, (int, float)) and not self.tol > 0:
            raise ValueError(f"tol must be > 0, got {self.tol}")

    def compiled(self):
        return eqx.tree_at(lambda s: s.max_iterations, self, jnp.asarray(self.max_iterations))

    def init(self, objective, G0):
        # No projection and no evaluation here: the first step projects G0 onto the face and evaluates it
        # through the loop's own calls (one copy of each in the compiled loop, no program of its own).
        problem, margin, bound, active = objective.problem, objective.margin, objective.bound, objective.active
        G0 = jnp.asarray(G0)
        shapes = jax.eval_shape(lambda G: face_point(problem, G, margin, bound, active, skip_fallback=True), G0)
        point0 = eqx.tree_at(lambda p: p.G, jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shapes), G0)
        false = jnp.asarray(False)
        return _FaceState(point0, jnp.asarray(self.initial_radius), jnp.asarray(0), jnp.asarray(0), false, false,
                          jnp.asarray(True))

    def step(self, objective, st):
        problem, margin, bound, active = objective.problem, objective.margin, objective.bound, objective.active
        pt, fresh = st.point, st.fresh
        red = reduce_to_face(pt)
        y = jnp.where(fresh, 0.0, trust_region_step(red.g, red.H, st.radius))
        predicted = -(red.g @ y + 0.5 * y @ red.H @ y)
        trial, _ = project_onto_face(problem, pt.G * (1.0 + (red.Z @ y).reshape(pt.G.shape)), margin, bound, active)
        feasible = _feasible(problem, trial, margin, bound, active)
        new = face_point(problem, trial, margin, bound, active, skip_fallback=~feasible)
        ratio, in_noise = self.update.ratio(pt.J, new.J, predicted)
        accept = feasible & jnp.isfinite(new.J) & (new.J > 0) & self.update.accept(pt.J, new.J, ratio, in_noise)
        # The first step takes the projected start as it is (feasible or not: the face's own start).
        accept = accept | fresh
        radius = jnp.where(fresh, st.radius, self.update.radius(st.radius, ratio, accept, jnp.linalg.norm(y)))
        point = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new, pt)
        stalled = (radius < self.min_radius) & ~fresh
        return _FaceState(point, radius, st.iterations + jnp.where(fresh, 0, 1),
                          st.accepted + (accept & ~fresh), _converged(point, self.tol) | stalled, stalled,
                          jnp.asarray(False))

    def terminate(self, objective, st):
        return (st.done | (st.iterations >= self.max_iterations)) & ~st.fresh

    def is_iteration(self, objective, st):
        return ~st.fresh

    def postprocess(self, objective, st):
        red = _reduce_jit(st.point)
        result = ("trust_region_collapsed" if bool(st.stalled) else "successful" if bool(st.done)
                  else "max_steps_reached")
        return SolverOutcome(G=st.point.G, iterations=int(st.iterations), result=result, history=red, state=st)


@eqx.filter_jit
def _reduce_jit(pt):
    return reduce_to_face(pt)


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
        its loop (`FaceNewton` under `jflex.design.solvers.loop`) is.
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
    out = iterative_solve(FaceNewton(max_iterations=int(max_iterations), tol=float(tol)),
                          FaceObjective(problem, float(margin), bound, active), G)
    st, red = out.state, out.history
    nu = np.asarray(red.nu)
    converged = bool(red.stationarity <= tol) and bool(np.all(nu >= 0))
    return FaceResult(
        G=st.point.G, cost=float(st.point.J), stationarity=float(red.stationarity),
        multipliers=dict(zip(active, nu.tolist())), iterations=int(st.iterations), accepted=int(st.accepted),
        converged=converged, stalled=bool(st.stalled),
        eigenvalue_condition=_eigenvalue_conditions(problem, st.point.G, active), wall_time_s=time.perf_counter() - t0,
    )
