"""The interior point: barrier Newton on phi_mu(G) = J(G) + mu B(G) (paper Section 3, eq. 21-23).

    phi_mu(G) = J(G) + mu * B(G),   B = log trace X_m + [log trace X_r],

where X_m solves (A_c + margin I) X + X (A_c + margin I)^T + I = 0 (finite iff the margin holds) and X_r
the Lyapunov equation of the Cayley transform of A_c / max_pole_magnitude (finite iff all poles lie
inside that disc): the barrier terms of the `jflex.design.SpectralConstraints`. phi is minimised for a
decreasing sequence of mu by a trust-region Newton method with the exact Hessian (the closed forms of
`jflex.design.derivatives.derivatives`), in coordinates relative to the gains of each stage. Every trial point that
violates a constraint is rejected.

`BarrierNewton` is the solver (`jflex.design.solvers.AbstractDesignSolver`; driven in compiled chunks by
`jflex.design.iterative_solve`); `barrier_newton_run` runs the same loop in a `lax.while_loop` for callers
inside a compiled batch (`jflex.batch`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from ..linalg import TrustRegionUpdate, solve_lyapunov
from ..linalg import trust_region_step_eigh as _trust_region_step_eigh
from ._constraints import SpectralConstraints
from ._iterate import AbstractDesignSolver, SolverOutcome, iterative_solve, loop
from ._ltr import LTRProblem, closed_loop, ltr_cost
from ._ltr_derivatives import (cayley_transform, derivatives, eigen_factor, eigen_term_derivatives,
                               kron_derivatives, term_values)

#: The interior point's acceptance and radius update: accept at ratio > 1e-4 (or within 100 eps |phi|
#: of stationarity), shrink to a quarter of min(|p|, radius) below 0.25, double (at most 10) above 0.75.
INTERIOR_UPDATE = TrustRegionUpdate(accept_ratio=1e-4, shrink_ratio=0.25, shrink=0.25, shrink_to_step=True,
                                    grow_ratio=0.75, grow_fraction=0.99, max_radius=10.0, noise=100.0)



def _eigvals(M):
    """Eigenvalues for feasibility tests only (no derivative flows through them)."""
    return jnp.linalg.eigvals(jax.lax.stop_gradient(M))


def is_feasible(obj, G, margin, max_pole_magnitude):
    """Whether G is finite and meets the margin (and the bound): `SpectralConstraints.is_feasible`."""
    ev = _eigvals(closed_loop(obj.problem, G))
    return SpectralConstraints(margin, max_pole_magnitude).is_feasible(ev) & jnp.all(jnp.isfinite(G))


def spectral_barrier(problem, G, margin, max_pole_magnitude):
    """B(G) = log trace X_m [+ log trace X_r] (module docstring) by `jflex.solve_lyapunov`, differentiable by JAX.

    The reference against which the tests check the closed forms; no feasibility test (the caller's).

    Arguments:
        problem: the `LTRProblem` (or any problem with A_aug, B_aug, C_aug).
        G: the gain.
        margin: the shift of the margin barrier (the margin; -c for the stabilising start's function).
        max_pole_magnitude: the radius of the pole-magnitude barrier, or None.

    Returns:
        The scalar barrier.
    """
    n = problem.A_aug.shape[0]
    eye = jnp.eye(n)
    Ac = closed_loop(problem, G)
    X = solve_lyapunov(Ac + margin * eye, eye, check=False)
    b = jnp.log(jnp.trace(X))
    if max_pole_magnitude is not None:
        b = b + jnp.log(jnp.trace(solve_lyapunov(cayley_transform(Ac, max_pole_magnitude), eye, check=False)))
    return b


def barrier_objective(problem, G, mu, formulation, margin, max_pole_magnitude):
    """phi(G, mu): J (J of the shifted loop for "shifted") plus mu times the barrier; inf where infeasible.

    By `jflex.solve_lyapunov` (differentiable by JAX): the function whose closed-form model `phi_model` is.

    Arguments:
        problem: an `Objective` (the problem and a feasible gain used in place of infeasible ones).
        G: the gain.
        mu: the barrier weight.
        formulation: "margin" or "shifted".
        margin, max_pole_magnitude: the spectral constraints.

    Returns:
        phi (inf where G violates a constraint).
    """
    ok = is_feasible(problem, G, margin, max_pole_magnitude)
    # Infeasible points are mapped to a fixed stable loop before the solves so
    # that no NaN is produced; their value is then replaced by inf.
    Gs = jnp.where(ok, G, jax.lax.stop_gradient(problem.G_safe))
    if formulation == "shifted":
        value = ltr_cost(problem.problem, Gs, shift=margin, check=False)
        if max_pole_magnitude is not None:
            value = value + mu * spectral_barrier(problem.problem, Gs, 0.0, max_pole_magnitude)
    else:
        value = ltr_cost(problem.problem, Gs, check=False) + mu * spectral_barrier(
            problem.problem, Gs, margin, max_pole_magnitude)
    return jnp.where(ok & jnp.isfinite(value) & (value > 0), value, jnp.inf)


class Objective(eqx.Module):
    """The problem and a feasible gain (used in place of infeasible trial points)."""

    problem: LTRProblem
    G_safe: Array


def autodiff_model(phi):
    """model(G, mu) -> (phi, grad phi, Hessian (k, k)) by ``jax.value_and_grad`` and ``jax.hessian``.

    The reference against which the tests check the closed forms of `phi_model`.
    """
    vg = jax.value_and_grad(phi)
    hess = jax.hessian(phi)

    def model(G, mu):
        f, g = vg(G, mu)
        return f, g, hess(G, mu).reshape(G.size, G.size)

    return model


def _factor_below(problem, G, bound):
    """(eigen_factor of the closed loop at G, whether G is finite and every Re lambda < bound)."""
    factor = eigen_factor(closed_loop(problem, G))
    return factor, (jnp.max(factor.lam.real) < bound) & jnp.all(jnp.isfinite(G))


class _Model(eqx.Module):
    """A model of phi evaluated in two phases (see `_trust_region_loop`).

    ``value(G, mu) -> (phi, aux)``, phi = inf where infeasible, and
    ``derivatives(G, mu, aux) -> (phi, gradient, Hessian (k, k), accurate)``, the
    value repeated (the second phase may recompute it more accurately). Where
    ``accurate`` is False (the eigen basis of the closed forms was not accurate
    at G) the derivatives are those of ``exact(G, mu) -> (phi, gradient,
    Hessian)`` (the Kronecker solves), which the loop computes itself
    (`complete`) or leaves to the host (``host_fallback``). Calling the model
    runs both phases and the fallback.
    """

    value: Any = eqx.field(static=True)
    derivatives: Any = eqx.field(static=True)
    exact: Any = eqx.field(static=True, default=None)

    def complete(self, G, mu, aux):
        """(phi, gradient, Hessian) at G: the second phase, or ``exact`` where it is not accurate."""
        f, g, H, accurate = self.derivatives(G, mu, aux)
        if self.exact is None:
            return f, g, H
        return jax.lax.cond(accurate, lambda: (f, g, H), lambda: self.exact(G, mu))

    def __call__(self, G, mu):
        f, aux = self.value(G, mu)
        return self.complete(G, mu, aux)


def _as_model(model) -> _Model:
    """A `_Model`; a plain model(G, mu) -> (phi, gradient, Hessian) is evaluated whole in the first phase."""
    if isinstance(model, _Model):
        return model

    def value(G, mu):
        out = model(G, mu)
        return out[0], (out, jnp.asarray(mu))

    def derivatives(G, mu, aux):
        # The whole evaluation was made at the weight aux[1]: reused at that weight, redone at another.
        out, at = aux
        return (*jax.lax.cond(mu == at, lambda: out, lambda: model(G, mu)), jnp.asarray(True))

    return _Model(value, derivatives)


def terms_model(evaluate) -> _Model:
    """The `_Model` of phi = J + mu sum_i B_i from ``evaluate(G) -> (ok, (J, g, H), ((B_i, g_i, H_i), ...))``.

    The whole evaluation is the first phase and does not depend on mu, so the derivatives at a new barrier
    weight are a sum of the stored parts (no second evaluation in the compiled loop); phi is inf where not
    ``ok`` or not finite.
    """

    def combine(parts, mu):
        ok, (f, g, H), barriers = parts
        for b, gb, Hb in barriers:
            f, g, H = f + mu * b, g + mu * gb, H + mu * Hb
        return jnp.where(ok & jnp.isfinite(f), f, jnp.inf), g, H, jnp.asarray(True)

    def value(G, mu):
        parts = evaluate(G)
        return combine(parts, mu)[0], parts

    return _Model(value, lambda G, mu, parts: combine(parts, mu))


def mu_free_model(model, exact=None) -> _Model:
    """The `_Model` of a model(G, mu) that does not read mu (a stabilisation stage's function): evaluated whole
    in the first phase and reused at any weight.

    With ``exact`` (G -> (phi, gradient, Hessian), the Kronecker fallback), ``model`` returns (phi, gradient,
    Hessian, accurate) in the eigen basis (see `_Model`).
    """

    def value(G, mu):
        out = model(G, mu)
        return out[0], out

    if exact is None:
        return _Model(value, lambda G, mu, out: (*out, jnp.asarray(True)))
    return _Model(value, lambda G, mu, out: out, lambda G, mu: exact(G))


def phi_model(obj, formulation, margin, max_pole_magnitude, solver="auto"):
    """The `_Model` of `barrier_objective`, the same function (inf where infeasible).

    The derivatives are the closed forms of `jflex.design`: one
    eigendecomposition of the closed loop serves the feasibility test, J, the
    margin barrier and the pole-magnitude barrier (``solver``, see
    `jflex.design.derivatives.derivatives`). The first phase
    (`jflex.design.derivatives.term_values`) costs the eigendecomposition and one
    Lyapunov solve per term, about a third of the whole; the second
    (`term_derivatives`) adds the adjoint solves, the Hessians and, where the
    eigen basis is not accurate, the Kronecker fallback.
    """
    # The terms of `barrier_objective`: J (shifted: at the margin) and the barriers of `spectral_barrier` times mu (shifted: at margin 0).
    constraints = SpectralConstraints(margin, max_pole_magnitude)
    terms = ((("cost", margin),) if formulation == "shifted" else (("cost", 0.0),)) + constraints.barrier_terms(
        formulation)

    def phi_of(values, mu, ok):
        f = values[0] + mu * sum(values[1:])
        return jnp.where(ok & jnp.isfinite(f) & (f > 0), f, jnp.inf)

    def value(G, mu):
        factor = eigen_factor(closed_loop(obj.problem, G))
        ok = constraints.is_feasible(factor.lam) & jnp.all(jnp.isfinite(G))
        # Infeasible points are mapped to the feasible G_safe before the solves (no NaN); their value is inf.
        Gs, factor = jax.lax.cond(ok, lambda: (G, factor),
                                  lambda: (obj.G_safe, eigen_factor(closed_loop(obj.problem, obj.G_safe))))
        if solver == "kron":  # the reference: everything in the first phase
            parts = derivatives(obj.problem, Gs, terms, solver="kron")
            return phi_of(tuple(v for v, _, _ in parts), mu, ok), (Gs, factor, ok, parts)
        first = term_values(obj.problem, Gs, terms, factor)
        return phi_of(first.values, mu, ok), (Gs, factor, ok, first)

    def combine(parts, mu, ok):
        (f, g, H), *barriers = parts
        for _, gb, Hb in barriers:
            g, H = g + mu * gb, H + mu * Hb
        return phi_of(tuple(v for v, _, _ in parts), mu, ok), g, H

    def derivatives_of(G, mu, aux):
        Gs, factor, ok, first = aux
        if solver == "kron":
            return (*combine(first, mu, ok), jnp.asarray(True))
        parts, accurate = eigen_term_derivatives(obj.problem, Gs, terms, factor, first)
        # At an infeasible point (value inf, never taken) the eigen-basis result stands.
        return (*combine(parts, mu, ok), accurate | ~ok | (solver == "eig"))

    def exact(G, mu):
        return combine(kron_derivatives(obj.problem, G, terms), mu, jnp.asarray(True))

    return _Model(value, derivatives_of, None if solver == "kron" else exact)


# --------------------------------------------------------------------------- trust-region Newton


def _scaled_eigh(H, scale):
    """The eigendecomposition of the Hessian in the coordinates G / scale (symmetrised)."""
    s = scale.ravel()
    Hx = H * jnp.outer(s, s)
    e, V = jnp.linalg.eigh(0.5 * (Hx + Hx.T))
    return e, V


class _TRState(eqx.Module):
    G: Array
    f: Array
    g: Array
    H: Array
    mu: Array
    radius: Array
    scale: Array
    stage_iter: Array
    iterations: Array
    stage: Array
    stationarity: Array
    stalled: Array
    eigh: tuple  # (e, V) of the Hessian in the coordinates G / scale
    aux: Any  # the model's first phase at G (independent of mu): the derivatives at a new mu reuse it
    fresh: Array  # phi and its derivatives not yet evaluated: the first step evaluates them (see init)
    pending: Array  # the derivatives at G are not accurate: the host completes them (``host_fallback``)


def _trust_region_loop(model, *, mu_factor, mu_final, inner_tol, max_inner, max_iterations, max_stages,
                       update=None, host_fallback=False):
    """(init, cond, body) of the interior-point / trust-region Newton loop on phi(G, mu).

    ``model(G, mu)`` returns (phi, grad phi, Hessian of phi as a (k, k) matrix),
    phi = inf at infeasible G; a `_Model` is evaluated in two phases: the value
    at every trial point, the derivatives only where it is accepted (about a
    quarter of the trial points is rejected). The state carries phi, its
    derivatives, the model's first phase (which does not depend on mu) and the
    eigendecomposition of the scaled Hessian at the current iterate (a rejected
    step shrinks the region and reuses it): each iteration evaluates the first
    phase once, at the trial point, and the derivatives once, at the accepted
    point or at the new mu. The start is evaluated by the first step (``fresh``,
    not counted as an iteration), so the compiled loop holds one copy of each
    phase and no program of its own for the start. Under vmap the conditionals
    become selects and every phase is computed.

    Where the model's second phase is not accurate (`_Model`), its fallback is computed in the loop, or,
    with ``host_fallback``, the loop stops with ``pending`` set and `complete_pending` (a program of its
    own, compiled only when needed) completes the state before the loop goes on: the compiled loop then
    holds no Kronecker solve. Both give the same iterates.

    The step is the exact trust-region step of the scaled model; its acceptance and the radius
    update are ``update`` (`jflex.linalg.TrustRegionUpdate`, default `INTERIOR_UPDATE`). `BarrierNewton`
    is this loop behind the solver interface of `jflex.design.iterative_solve`.
    """

    def rescale(G):
        a = jnp.abs(G)
        return a + 1e-3 * jnp.max(a) + 1e-12

    model = _as_model(model)
    update = INTERIOR_UPDATE if update is None else update

    def init(G0, mu0):
        # No model evaluation here: the first step evaluates phi and its derivatives at G0 through the
        # loop's own model call (one copy of the model in the compiled loop, no program of its own for init).
        G0 = jnp.asarray(G0)
        k = G0.size
        eye = jnp.eye(k, dtype=G0.dtype)
        return _TRState(
            G=G0, f=jnp.asarray(jnp.inf, G0.dtype), g=jnp.zeros_like(G0), H=eye, mu=jnp.asarray(mu0),
            radius=jnp.asarray(1.0), scale=rescale(G0), stage_iter=jnp.asarray(0), iterations=jnp.asarray(0),
            stage=jnp.asarray(0), stationarity=jnp.asarray(jnp.inf), stalled=jnp.asarray(False),
            eigh=(jnp.ones(k, G0.dtype), eye), fresh=jnp.asarray(True), pending=jnp.asarray(False),
            aux=jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(model.value, G0, mu0)[1]),
        )

    def cond(st):
        done = (st.stage >= max_stages) | (st.iterations >= max_iterations) | (~jnp.isfinite(st.f) & ~st.fresh)
        return (~done | st.fresh) & ~st.pending

    def body(st):
        f = st.f
        s = st.scale.ravel()
        gx = st.g.ravel() * s
        Hx = st.H * jnp.outer(s, s)
        rs = jnp.linalg.norm(gx) / jnp.abs(f)
        fresh = st.fresh
        p = jnp.where(fresh, 0.0, _trust_region_step_eigh(gx, st.eigh, st.radius))
        G_new = st.G + (p * s).reshape(st.G.shape)
        f_new, aux = model.value(G_new, st.mu)
        pred = -(gx @ p + 0.5 * p @ Hx @ p)
        # Next to a stationary point the predicted decrease falls below the rounding of phi and the ratio is
        # noise: the Newton step is then taken if phi does not rise by more than its rounding (``noise``).
        ratio, in_noise = update.ratio(f, f_new, pred)
        accept = update.accept(f, f_new, ratio, in_noise) & ~fresh
        radius = jnp.where(fresh, st.radius, update.radius(st.radius, ratio, accept, jnp.linalg.norm(p)))
        G = jnp.where(accept, G_new, st.G)
        # The first phase at the new iterate: the trial's if taken (the first step's trial is G0 itself).
        taken = accept | fresh
        aux_at_G = jax.tree.map(lambda a, b: jnp.where(taken, a, b), aux, st.aux)
        stalled = radius < 1e-13
        stage_done = ((rs <= inner_tol) | (st.stage_iter + 1 >= max_inner) | stalled) & ~fresh
        last_stage = st.mu * mu_factor < mu_final * jnp.abs(jnp.where(accept, f_new, f))
        # A stalled stage ends the run: the barrier point is then within rounding of the margin.
        run_ends = last_stage | stalled | (st.stage + 1 >= max_stages) | (st.iterations + 1 >= max_iterations)
        new_mu = stage_done & ~run_ends
        next_mu = jnp.where(new_mu, st.mu * mu_factor, st.mu)
        next_stage = jnp.where(stage_done, jnp.where(last_stage | stalled, max_stages, st.stage + 1), st.stage)
        # One derivative evaluation per iteration, at the new iterate and the new weight (the first phase does
        # not depend on mu); under vmap the cond becomes a select and it is made at every iteration.
        if host_fallback:
            f_cur, g_cur, H_cur, accurate = jax.lax.cond(
                taken | new_mu, lambda: model.derivatives(G, next_mu, aux_at_G),
                lambda: (f, st.g, st.H, jnp.asarray(True)))
        else:
            f_cur, g_cur, H_cur = jax.lax.cond(taken | new_mu, lambda: model.complete(G, next_mu, aux_at_G),
                                               lambda: (f, st.g, st.H))
            accurate = jnp.asarray(True)
        scale = jnp.where(stage_done, rescale(G), st.scale)
        eigh = jax.lax.cond(accept | stage_done | fresh, lambda: _scaled_eigh(H_cur, scale), lambda: st.eigh)
        return _TRState(
            G=G,
            f=f_cur,
            g=g_cur,
            H=H_cur,
            mu=next_mu,
            radius=jnp.where(stage_done, jnp.maximum(radius, 1.0), radius),
            scale=scale,
            stage_iter=jnp.where(stage_done | fresh, 0, st.stage_iter + 1),
            iterations=st.iterations + jnp.where(fresh, 0, 1),
            stage=next_stage,
            stationarity=jnp.where(fresh, st.stationarity, rs),
            stalled=stalled & ~fresh,
            eigh=eigh,
            aux=aux_at_G,
            fresh=jnp.asarray(False),
            pending=~accurate,
        )

    return init, cond, body


def complete_pending(model, st: _TRState) -> _TRState:
    """The state of `_trust_region_loop` with its pending derivatives computed by the model's fallback
    (``exact``) at (G, mu), and the eigendecomposition of the scaled Hessian that goes with them."""
    f, g, H = _as_model(model).exact(st.G, st.mu)
    return eqx.tree_at(lambda s: (s.f, s.g, s.H, s.eigh, s.pending), st,
                       (f, g, H, _scaled_eigh(H, st.scale), jnp.asarray(False)))


def sum_models(models) -> _Model:
    """The `_Model` of the sum of the models' (value, gradient, Hessian); inf if any value is.

    Each model's two phases are kept (the first phase of the sum is every model's first phase). A Python sum,
    not a vmap: a vmap of the models inside the optimiser's loop deadlocks on CPU with jaxlib 0.10.2
    (batched LAPACK, see `jflex.gain_schedule`).
    """
    models = [_as_model(m) for m in models]

    def value(G, mu):
        parts = [m.value(G, mu) for m in models]
        return sum(f for f, _ in parts), tuple(aux for _, aux in parts)

    def derivatives(G, mu, auxes):
        parts = [m.derivatives(G, mu, aux) for m, aux in zip(models, auxes)]
        accurate = functools.reduce(jnp.logical_and, [x[3] for x in parts])
        return (*(sum(x[i] for x in parts) for i in range(3)), accurate)

    def exact(G, mu):
        parts = [m.exact(G, mu) if m.exact is not None else m(G, mu) for m in models]
        return tuple(sum(x[i] for x in parts) for i in range(3))

    return _Model(value, derivatives, exact if any(m.exact is not None for m in models) else None)




class _FunctionObjective(eqx.Module):
    """An objective given as ``make_model(*args)`` (the model, see `_trust_region_loop`) and mu0."""

    make_model: Any = eqx.field(static=True)
    args: Any
    mu0: Array

    def model(self):
        return self.make_model(*self.args)


class BarrierObjective(eqx.Module):
    """phi_mu of `phi_model` on one problem: the problem with a feasible gain, the formulation, the
    constraints and the first barrier weight mu0 (absolute)."""

    obj: Objective
    mu0: Array
    formulation: str = eqx.field(static=True, default="margin")
    constraints: SpectralConstraints = eqx.field(default_factory=lambda: SpectralConstraints(0.01))

    def model(self):
        c = self.constraints
        return phi_model(self.obj, self.formulation, c.margin, c.max_pole_magnitude)


class BarrierNewton(AbstractDesignSolver):
    """Interior point with trust-region Newton steps on the exact Hessian (module docstring).

    Fields:
        mu0: the first barrier weight, relative to J at the start (mu = mu0 J(G0)).
        mu_factor: the factor of each barrier update (0 < mu_factor <= 1).
        mu_final: the last barrier weight, relative to phi: the run ends when mu mu_factor < mu_final |phi|.
        inner_tol: the relative stationarity |G o grad phi| / phi that ends a stage.
        max_inner: iterations per stage at most.
        max_iterations: iterations of the run at most.
        max_stages: stages at most.
        update: the acceptance and radius update (`jflex.linalg.TrustRegionUpdate`).
        host_fallback: where the eigen basis of the derivatives is not accurate, leave their Kronecker
            fallback to a program of its own, called from the host between compiled calls (`resume`), so
            that the compiled loop does not hold it (about half its compilation); False: in the loop, as
            `jflex.design.solvers.loop` needs under jit or vmap (`self_contained`).
    """

    mu0: float = 1e-4
    mu_factor: float = 0.2
    mu_final: float = 1e-10
    inner_tol: float = 1e-9
    max_inner: int = 60
    max_iterations: Any = 1500
    max_stages: int = 200
    update: TrustRegionUpdate = INTERIOR_UPDATE
    host_fallback: bool = eqx.field(static=True, default=True)
    driver: ClassVar[str] = "chunks"
    name: ClassVar[str] = "barrier-newton"

    def __check_init__(self):
        if isinstance(self.mu_factor, (int, float)) and not 0 < self.mu_factor <= 1:
            raise ValueError(f"mu_factor must be in (0, 1], got {self.mu_factor}")
        for name in ("max_inner", "max_stages"):
            v = getattr(self, name)
            if isinstance(v, (int, np.integer)) and v < 1:
                raise ValueError(f"{name} must be >= 1, got {v}")

    def options(self) -> dict:
        """The options as the loop takes them."""
        return dict(mu_factor=self.mu_factor, mu_final=self.mu_final, inner_tol=self.inner_tol,
                    max_inner=self.max_inner, max_iterations=self.max_iterations, max_stages=self.max_stages,
                    update=self.update, host_fallback=self.host_fallback)

    def compiled(self):
        # Arrays, so that a new budget or barrier weight does not recompile (mu0 is not read by the loop).
        return eqx.tree_at(lambda s: (s.max_iterations, s.mu0), self,
                           (jnp.asarray(self.max_iterations), jnp.asarray(self.mu0)))

    def _loop(self, objective):
        return _trust_region_loop(objective.model(), **self.options())

    def init(self, objective, G0):
        return self._loop(objective)[0](G0, objective.mu0)

    def step(self, objective, state):
        return self._loop(objective)[2](state)

    def terminate(self, objective, state):
        return ~self._loop(objective)[1](state)

    def is_iteration(self, objective, state):
        return ~state.fresh  # the first step evaluates phi and its derivatives at G0 (`_trust_region_loop`)

    def self_contained(self):
        return dataclasses.replace(self, host_fallback=False) if self.host_fallback else self

    def resume(self, objective, state):
        return _complete_pending(objective, state) if bool(state.pending) else None

    def postprocess(self, objective, state):
        limit = int(state.iterations) >= int(self.max_iterations)
        result = "nonfinite" if not np.isfinite(float(state.f)) and not bool(state.stalled) else None
        from ._solution import run_result_name

        result = result or run_result_name(bool(state.stalled), limit)
        events = (("run", dict(result=result, final_mu=float(state.mu), max_steps_reached=limit)),)
        return SolverOutcome(G=state.G, iterations=int(state.iterations), result=result, events=events,
                             history=dict(final_mu=float(state.mu), inner_stationarity=float(state.stationarity)),
                             state=state)

    def objective(self, problem: LTRProblem, G0, constraints: SpectralConstraints, formulation: str = "margin"):
        """The `BarrierObjective` of ``problem`` from G0 (mu = mu0 J(G0))."""
        mu0 = self.mu0 * ltr_cost(problem, G0, check=False)
        return BarrierObjective(Objective(problem, jnp.asarray(G0)), mu0, formulation, constraints)


@eqx.filter_jit
def _complete_pending(objective, state):
    return complete_pending(objective.model(), state)


def barrier_newton_run(model, G0, mu0, **loop_options):
    """Interior-point / trust-region Newton loop in a `lax.while_loop` (jit- and vmap-compatible).

    ``model(G, mu)`` as in `_trust_region_loop`; ``loop_options`` the fields of `BarrierNewton` but mu0.
    Returns the final state.
    """
    return loop(BarrierNewton(**loop_options), _FunctionObjective(lambda: model, (), mu0), G0)


def barrier_newton_host(make_model, args, G0, mu0, loop_options, on_chunk=None):
    """`BarrierNewton` with the model ``make_model(*args)``, driven in chunks; the final state.

    ``loop_options``: (name, value) pairs of `BarrierNewton` fields (mu0 excluded); ``on_chunk`` as in
    `jflex.design.iterative_solve`.
    """
    solver = BarrierNewton(**dict(loop_options))
    return iterative_solve(solver, _FunctionObjective(make_model, args, jnp.asarray(mu0)), G0, on_chunk=on_chunk,
                           postprocess=False)
