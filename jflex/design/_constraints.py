"""The spectral constraints of the compensator problem as objects (paper Section 3, eq. 21-23, and the bound).

The canonical problem is

    minimise J(G)  s.t.  c_m(G) = alpha(A_c) + margin <= 0,
                         c_f(G) = (max |lambda(A_c)| - bound) / bound <= 0   (optional bandwidth bound),

with A_c = A~ - B~ G C~ the closed loop of eq. (20). Each constraint is an `eqx.Module` with its data
(the margin or the bound) as a field and:

- ``of_eigenvalues(lam)``: its value over the whole spectrum (the feasibility test);
- ``value(problem, G)``: its value as a function of G that JAX can differentiate (for `jflex.kkt_residual`);
- ``barrier_term``: the log-barrier term of the interior point that keeps it (`jflex.design.derivatives.term_values`);
- ``face_parts(...)``: value, gradient and Hessian on the eigenvalue that carries it (the face method).

Where the eigenvalue that carries the margin or the bound is about to coalesce with another, the
constraint is not smooth; it is then held on the pair as a cluster (`MarginPairSum`, `MarginPairProduct`,
`BoundPairProduct`, `BoundPairQ`): functions of the trace s and determinant p of A_c on the pair's
invariant subspace (`pair_invariants`), smooth through the coalescence.

`SpectralConstraints` is the set of one problem (margin and optional bound): its ``is_feasible`` is the one
feasibility test of the interior point, the Moerder-Calise step, the face method's trial points and the
result, and ``near_active`` lists the constraints near their bound, as `jflex.kkt_residual` and the
active-set phase need them. Adding a constraint: a class here, registered in `CONSTRAINT_TYPES`.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Complex, Float

from ._ltr import LTRProblem, closed_loop
from ._ltr_derivatives import EigenFactor, eigen_factor

#: The condition number of an eigenvalue above which it is taken to be about to coalesce with another (and
#: its pair's cluster constraints replace it). The derivatives of a single eigenvalue grow with its condition
#: number (the second ones with its square): on the paper problem (2, 2) with the bound, the face of the
#: fastest eigenvalue at condition 4.2e3 took 3,655-4,768 face iterations and ended at a point that
#: rounding moved (certified on two BLAS threads, stalled at KKT 4e-5 after an unrelated change), where the
#: pair's face converges in about 170 to the same point on one and two threads (docs/compensator.md).
DEFECTIVE_CONDITION = 1e3

#: Newton steps on the invariant-subspace equation of a pair (from the subspace at the point
#: itself: exact first and second derivatives there, values converged to rounding nearby).
PAIR_SUBSPACE_STEPS = 4


# --------------------------------------------------------------------------- eigenvalue pieces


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
    """(c_sum, c_product) of the margin's cluster form: both roots of z^2 - s z + p have Re z <= -margin iff both <= 0."""
    return s / 2 + margin, -(margin * margin + s * margin + p) / _pair_scale(margin)


def bound_pair_constraints(s, p, bound):
    """(c_fast_product, c_fast_q) of the bound's cluster form: both roots of z^2 - s z + p (real s, p) lie in
    |z| <= bound iff both <= 0 (the Jury test)."""
    b2 = bound * bound
    return (p - b2) / b2, (bound * jnp.abs(s) - b2 - p) / b2


def _eigs_differentiable(problem: LTRProblem, G):
    M = problem.A_aug - problem.B_aug @ G @ problem.C_aug
    return jax.lax.linalg.eig(M, compute_left_eigenvectors=False, compute_right_eigenvectors=False,
                              enable_eigvec_derivs=True)[0]


# --------------------------------------------------------------------------- the constraints


def _xp(x):
    """numpy for a numpy array (host-side tests: no JAX dispatch, no compiled program), jax.numpy otherwise."""
    return np if isinstance(x, np.ndarray) else jnp


def _concrete(x):
    return isinstance(x, (int, float, np.floating, np.integer))


def _check_margin(margin):
    if _concrete(margin) and not margin >= 0:
        raise ValueError(f"margin must be >= 0, got {margin}")


def _check_bound(bound):
    if _concrete(bound) and not bound > 0:
        raise ValueError(f"max_pole_magnitude must be > 0, got {bound}")


class AbstractSpectralConstraint(eqx.Module):
    """A constraint c(G) <= 0 on the closed-loop spectrum.

    Class attributes: ``name`` (its key in `CONSTRAINT_TYPES`), ``single`` (the constraint held on one
    eigenvalue that it is, or whose cluster form it belongs to), ``cluster`` (None, or "slow"/"fast":
    the pair it is held on), ``scale`` (the unit of its value for "near its bound" tests).
    """

    name: ClassVar[str]
    single: ClassVar[str]
    cluster: ClassVar[str | None] = None

    @property
    def scale(self) -> float:
        return 1.0


class StabilityMargin(AbstractSpectralConstraint):
    """c_m(G) = alpha(A_c) + margin <= 0: every closed-loop pole at or left of -margin (eq. 21's constraint).

    Fields: ``margin`` (>= 0, 1 / time).
    """

    margin: float
    name: ClassVar[str] = "margin"
    single: ClassVar[str] = "margin"

    def __check_init__(self):
        _check_margin(self.margin)

    @property
    def scale(self) -> float:
        return max(self.margin, 1e-12)

    def of_eigenvalues(self, lam):
        xp = _xp(lam)
        return xp.max(xp.real(lam)) + self.margin

    def holds(self, lam):
        """Strict: alpha < -margin."""
        xp = _xp(lam)
        return xp.max(xp.real(lam)) < -self.margin

    def value(self, problem, G):
        return jnp.max(jnp.real(_eigs_differentiable(problem, G))) + self.margin

    @property
    def barrier_term(self):
        """log trace X_m, (A_c + margin I) X + X (.)^T + I = 0: finite iff the margin holds."""
        return ("log_trace", self.margin)

    def face_parts(self, lam, beta, gamma, km, kf):
        g, H = eigenvalue_derivatives(lam, beta, gamma, km)
        return jnp.real(lam[km]) + self.margin, jnp.real(g), jnp.real(H)


class PoleBound(AbstractSpectralConstraint):
    """c_f(G) = (max |lambda(A_c)| - bound) / bound <= 0: every pole within |lambda| <= bound (bandwidth).

    Fields: ``bound`` (> 0, 1 / time).
    """

    bound: float
    name: ClassVar[str] = "pole_magnitude"
    single: ClassVar[str] = "pole_magnitude"

    def __check_init__(self):
        _check_bound(self.bound)

    def of_eigenvalues(self, lam):
        xp = _xp(lam)
        return (xp.max(xp.abs(lam)) - self.bound) / self.bound

    def holds(self, lam):
        """Strict: max |lambda| < bound."""
        xp = _xp(lam)
        return xp.max(xp.abs(lam)) < self.bound

    def value(self, problem, G):
        return (jnp.max(jnp.abs(_eigs_differentiable(problem, G))) - self.bound) / self.bound

    @property
    def barrier_term(self):
        """log trace X_r of the Cayley transform of A_c / bound: finite iff every pole is inside the disc."""
        return ("cayley_log_trace", self.bound)

    def face_parts(self, lam, beta, gamma, km, kf):
        g, H = eigenvalue_derivatives(lam, beta, gamma, kf)
        r = jnp.abs(lam[kf])
        d1 = jnp.real(jnp.conj(lam[kf]) * g) / r
        d2 = (jnp.real(jnp.outer(jnp.conj(g), g)) + jnp.real(jnp.conj(lam[kf]) * H)) / r - jnp.outer(d1, d1) / r
        return (r - self.bound) / self.bound, d1 / self.bound, d2 / self.bound


class AbstractClusterConstraint(AbstractSpectralConstraint):
    """A constraint on a pair of eigenvalues through the invariants (s, p) of the pair (`pair_invariants`)."""

    def from_invariants(self, s, p):
        raise NotImplementedError

    def value_on(self, problem, G, U):
        s, p = pair_invariants(closed_loop(problem, G), U)
        return self.from_invariants(s, p)

    def value(self, problem, G):
        """At G, the pair's subspace taken at G (no derivative through the basis)."""
        U = jax.lax.stop_gradient(_pair_basis(eigen_factor(closed_loop(problem, jax.lax.stop_gradient(G))),
                                              self.cluster))
        return self.value_on(problem, G, U)


class _MarginCluster(AbstractClusterConstraint):
    """The margin's cluster form on the two rightmost eigenvalues: entry ``index`` of
    `margin_pair_constraints`."""

    margin: float
    single: ClassVar[str] = "margin"
    cluster: ClassVar[str] = "slow"
    index: ClassVar[int]

    @property
    def scale(self) -> float:
        return max(self.margin, 1e-12)

    def from_invariants(self, s, p):
        return margin_pair_constraints(s, p, self.margin)[self.index]


class _BoundCluster(AbstractClusterConstraint):
    """The bound's cluster form on the two largest eigenvalues: entry ``index`` of `bound_pair_constraints`."""

    bound: float
    single: ClassVar[str] = "pole_magnitude"
    cluster: ClassVar[str] = "fast"
    index: ClassVar[int]

    def from_invariants(self, s, p):
        return bound_pair_constraints(s, p, self.bound)[self.index]


class MarginPairSum(_MarginCluster):
    """c_sum = s / 2 + margin <= 0 on the two rightmost eigenvalues (the margin's cluster form, with `MarginPairProduct`)."""

    name: ClassVar[str] = "pair_sum"
    index: ClassVar[int] = 0


class MarginPairProduct(_MarginCluster):
    """c_product = -q(-margin) / margin^2 <= 0, q(z) = z^2 - s z + p, on the two rightmost eigenvalues."""

    name: ClassVar[str] = "pair_product"
    index: ClassVar[int] = 1


class BoundPairProduct(_BoundCluster):
    """c_fast_product = (p - bound^2) / bound^2 <= 0 on the two largest eigenvalues (Jury test, with `BoundPairQ`)."""

    name: ClassVar[str] = "fast_pair_product"
    index: ClassVar[int] = 0


class BoundPairQ(_BoundCluster):
    """c_fast_q = (bound |s| - bound^2 - p) / bound^2 <= 0 on the two largest eigenvalues."""

    name: ClassVar[str] = "fast_pair_q"
    index: ClassVar[int] = 1


#: Every constraint type by name, in the fixed order of the face method.
CONSTRAINT_TYPES = {cls.name: cls for cls in
                    (StabilityMargin, MarginPairSum, MarginPairProduct, PoleBound, BoundPairProduct, BoundPairQ)}
CONSTRAINTS = tuple(CONSTRAINT_TYPES)
#: The margin's cluster form (two rightmost eigenvalues) and the bound's (two largest).
PAIR_CONSTRAINTS = tuple(n for n, c in CONSTRAINT_TYPES.items() if c.cluster == "slow")
FAST_PAIR_CONSTRAINTS = tuple(n for n, c in CONSTRAINT_TYPES.items() if c.cluster == "fast")
#: The constraints held on the largest eigenvalue(s): the bound, in either form.
BOUND_CONSTRAINTS = tuple(n for n, c in CONSTRAINT_TYPES.items() if c.single == "pole_magnitude")
#: Each constraint held on one eigenvalue, with the cluster form that replaces it near a coalescence.
CLUSTER_FORMS = (("margin", PAIR_CONSTRAINTS), ("pole_magnitude", FAST_PAIR_CONSTRAINTS))
SINGLE_CONSTRAINTS = tuple(single for single, _ in CLUSTER_FORMS)


def make_constraint(name: str, margin, bound) -> AbstractSpectralConstraint:
    """The constraint ``name`` of `CONSTRAINT_TYPES` with the problem's margin or bound."""
    cls = CONSTRAINT_TYPES[name]
    return cls(bound) if cls.single == "pole_magnitude" else cls(margin)


@eqx.filter_jit
def _spectral_summary(problem, G):
    """The eigen factor of A_c(G), every eigenvalue's condition number and the indices `_tracked` picks: the
    spectral facts `SpectralConstraints.near_active` decides on, in one compiled call."""
    factor = eigen_factor(closed_loop(problem, G))
    return factor, eigenvalue_conditions(factor), _tracked(factor.lam)


class SpectralConstraints(eqx.Module):
    """The spectral constraints of one problem: the margin and, optionally, the pole-magnitude bound.

    Fields:
        margin: the stability margin (>= 0).
        max_pole_magnitude: the bound on every |lambda| (None: no bound).
    """

    margin: float
    max_pole_magnitude: float | None = None

    def __check_init__(self):
        _check_margin(self.margin)
        if self.max_pole_magnitude is not None:
            _check_bound(self.max_pole_magnitude)

    @property
    def singles(self) -> tuple[AbstractSpectralConstraint, ...]:
        """The constraints on one eigenvalue each: `StabilityMargin` and, with a bound, `PoleBound`."""
        out = (StabilityMargin(self.margin),)
        return out if self.max_pole_magnitude is None else out + (PoleBound(self.max_pole_magnitude),)

    def get(self, name: str) -> AbstractSpectralConstraint:
        return make_constraint(name, self.margin, self.max_pole_magnitude)

    @classmethod
    def from_objects(cls, constraints) -> "SpectralConstraints":
        """The constraint set of a design from the constraint objects a user gives (``constraints=`` of
        `jflex.design_compensator` and `jflex.h2_design`).

        Arguments:
            constraints: a `StabilityMargin` (required, once), optionally a `PoleBound` (at most once),
                alone or in a list or tuple.

        Returns:
            The `SpectralConstraints`.

        Raises:
            ValueError: an object that is not one of these, a repeated kind, or no `StabilityMargin`.
        """
        objs = (constraints,) if isinstance(constraints, AbstractSpectralConstraint) else constraints
        if not isinstance(objs, (list, tuple)):
            raise ValueError("constraints must be a StabilityMargin, a PoleBound or a list of them, got "
                             f"{type(constraints).__name__}")
        margin, bound = None, None
        for c in objs:
            if isinstance(c, StabilityMargin):
                if margin is not None:
                    raise ValueError("constraints: StabilityMargin given twice")
                margin = c.margin
            elif isinstance(c, PoleBound):
                if bound is not None:
                    raise ValueError("constraints: PoleBound given twice")
                bound = c.bound
            else:
                raise ValueError(f"constraints: {type(c).__name__} is not a design constraint (StabilityMargin, "
                                 "PoleBound)")
        if margin is None:
            raise ValueError("constraints must include a StabilityMargin (a design needs a stable loop)")
        return cls(float(margin), None if bound is None else float(bound))

    @classmethod
    def from_options(cls, constraints, margin: float, max_pole_magnitude, default_margin: float) -> tuple:
        """(margin, max_pole_magnitude) of an entry point that takes either ``constraints=`` (objects,
        `from_objects`) or the keywords ``margin=`` / ``max_pole_magnitude=`` (``default_margin`` is its
        default margin, so that giving both is recognised).

        Raises:
            ValueError: both given, or bad constraint objects.
        """
        if constraints is None:
            return margin, max_pole_magnitude
        if margin != default_margin or max_pole_magnitude is not None:
            raise ValueError("give constraints= or margin= / max_pole_magnitude=, not both")
        spectral = cls.from_objects(constraints)
        return spectral.margin, spectral.max_pole_magnitude

    def is_feasible(self, lam, rtol: float = 0.0, *, margin: bool = True):
        """The feasibility test: alpha < -margin and max |lambda| < bound; with ``rtol`` > 0 the tolerant
        form alpha <= -margin (1 - rtol), max |lambda| <= bound (1 + rtol). ``margin=False`` tests the bound
        (and alpha < 0 when rtol > 0) only (the shifted formulation)."""
        xp = _xp(lam)
        re = xp.max(xp.real(lam))
        if rtol == 0.0:
            ok = (re < -self.margin) if margin else xp.asarray(True)
        else:
            ok = (re < 0) & ((re <= -self.margin * (1 - rtol)) if margin else True)
        if self.max_pole_magnitude is not None:
            rad = xp.max(xp.abs(lam))
            ok = ok & ((rad < self.max_pole_magnitude) if rtol == 0.0 else (rad <= self.max_pole_magnitude * (1 + rtol)))
        return ok

    def is_feasible_beside_pairs(self, lam, slow_pair: bool, fast_pair: bool):
        """The test on the eigenvalues that the face method's cluster constraints do not hold: with the
        margin's cluster active its two eigenvalues are left out of the margin test (alpha of the rest
        < -margin), with the bound's cluster its two out of the bound test (max |lambda| of the rest
        <= bound). Near a coalescence the computed eigenvalues of the pair carry errors of order
        sqrt(eps |A_c|): the pair's test is its cluster constraints'."""
        re, rad = jnp.sort(jnp.real(lam)), jnp.sort(jnp.abs(lam))
        ok = re[-3 if slow_pair else -1] < -self.margin
        if fast_pair:
            ok = ok & (rad[-3] <= self.max_pole_magnitude)
        elif self.max_pole_magnitude is not None:
            ok = ok & (rad[-1] <= self.max_pole_magnitude)
        return ok

    def barrier_terms(self, formulation: str = "margin"):
        """The interior point's barrier terms (`jflex.design.derivatives.term_values`) after J's: the margin's (the
        "shifted" formulation puts the margin into J and a log trace at shift 0 instead) and the bound's."""
        if formulation == "shifted":
            extra = () if self.max_pole_magnitude is None else (("log_trace", 0.0),)
        else:
            extra = (StabilityMargin(self.margin).barrier_term,)
        if self.max_pole_magnitude is not None:
            extra = extra + (PoleBound(self.max_pole_magnitude).barrier_term,)
        return extra

    def active_gradients(self, problem, G, rel_tol: float = 1e-2,
                         defective_condition: float = DEFECTIVE_CONDITION) -> list:
        """The constraints of `near_active` with their gradients in G: the ``active`` list of
        `jflex.design.kkt_from_gradients`, for every certificate (`kkt_residual`, `h2_design`, the
        multi-model design).

        Returns:
            A list of (name, grad c_i in G (flat numpy array), c_i).
        """
        return [(name, np.asarray(jax.grad(fn)(jnp.asarray(G))).ravel(), value)
                for name, fn, value in self.near_active(problem, G, rel_tol, defective_condition)]

    def near_active(self, problem: LTRProblem, G, rel_tol: float, defective_condition: float = DEFECTIVE_CONDITION):
        """The smooth constraints that are nearly active at G: a list of (name, fn(G), value).

        The margin and the bound, each within ``rel_tol`` of its bound (relative to its scale), unless the
        eigenvalue that carries it is about to coalesce with another (condition number above
        ``defective_condition``) and forms a conjugate or real pair with it: then its cluster form (each
        cluster constraint counted if nearly active). ``fn`` is differentiable by JAX.
        """
        factor, cond, tracked = _spectral_summary(problem, jnp.asarray(G))
        ev, cond = np.asarray(factor.lam), np.asarray(cond)
        k_margin, k_bound = (int(k) for k in tracked)
        out = []
        for single, k in zip(self.singles, (k_margin, k_bound)):
            value = float(single.of_eigenvalues(ev))
            if not value > -rel_tol * single.scale:
                continue
            forms = dict(CLUSTER_FORMS)[single.name]
            cluster = CONSTRAINT_TYPES[forms[0]].cluster
            if cond[k] > defective_condition and is_closed_pair(ev, cluster):
                U = _pair_basis(factor, cluster)
                for name in forms:
                    c = self.get(name)
                    fn = (lambda G, c=c, U=U: c.value_on(problem, G, U))
                    v = float(fn(G))
                    if v > -rel_tol * c.scale:
                        out.append((name, fn, v))
            else:
                out.append((single.name, (lambda G, c=single: c.value(problem, G)), value))
        return out
