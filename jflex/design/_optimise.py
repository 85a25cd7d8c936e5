"""Optimisation of the fixed-order LTR compensator (paper Section 3, eq. 21-23).

The canonical problem is

    minimise J(G)  subject to  spectral abscissa of A_c(G) <= -margin   (margin 0.01)

(and, optionally, every closed-loop pole inside |lambda| <= max_pole_magnitude),
solved to a KKT point measured in relative coordinates,

    kkt = min_{nu >= 0} max(|| G o (grad J + sum_i nu_i grad c_i) || / J, sum_i nu_i |c_i| / J),

with c_i the spectral constraints near their bound (o: entrywise product; the
minimum searched as `kkt_residual` says). The default
method is an interior-point method: the log-barrier

    phi_mu(G) = J(G) + mu * B(G),   B = log trace X_m + [log trace X_r],

where X_m solves (A_c + margin I) X + X (A_c + margin I)^T + I = 0 (finite iff
the margin holds, and -> inf like -log(distance) at the margin) and X_r the
Lyapunov equation of the Cayley transform of A_c / max_pole_magnitude (finite
iff all poles lie inside that disc), is minimised for a decreasing sequence of
mu by a trust-region Newton method with the exact Hessian (the closed forms of
`jflex.design`: one eigendecomposition of the closed loop per point,
a Kronecker factorisation where that is not accurate; the pole-magnitude
barrier through the Cayley transform in the same eigen basis; all checked
against jax.hessian through `solve_lyapunov` in the tests), in coordinates
relative to the gains of each stage (the gains reach 1e4 to 1e7 at
rho = 1e-6). Every trial point that violates the margin is rejected. The loop
is driven from Python in compiled chunks of iterations (see
`_trust_region_loop`); `barrier_newton_run` runs the same body in a
`lax.while_loop` for callers that need it inside a compiled batch (the gain
schedule and the multi-model design of `jflex.batch`).

The default call (no G0) makes the runs of `DEFAULT_PORTFOLIO` from the
default start and from `DEFAULT_STARTS` - 1 seeded perturbations of it
(`perturbed_starts`), keeps the lowest J, and polishes it with a long run at
the smallest barrier weights (`POLISH_OPTIONS`). With a pole-magnitude bound it then runs
the active-set phase (`jflex.design`): Newton on the face of the active
constraints, which reaches the KKT point the interior point only approaches.

Other methods, on the same barrier function and mu schedule (optax L-BFGS with
backtracking line search, optax Adam) or on J itself (Moerder-Calise fixed
point), are there for comparison and as cross-checks.
"""

from __future__ import annotations

import functools
import itertools
import time
from typing import Any, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from ..linalg import solve_lyapunov, spectral_abscissa
from ..linalg import trust_region_step_eigh as _trust_region_step_eigh
from ._active_set import (
    CLUSTER_FORMS,
    FACE_TOLERANCE,
    FAST_PAIR_CONSTRAINTS,
    PAIR_CONSTRAINTS,
    SINGLE_CONSTRAINTS,
    _cluster_values,
    _pair_basis,
    _tracked,
    eigenvalue_conditions,
    face_newton,
    is_closed_pair,
)
from ._active_set import CONSTRAINTS as FACE_CONSTRAINTS
from ._ltr import (
    LTRProblem,
    _check_gain,
    closed_loop,
    cost_check,
    ltr_cost,
    ltr_problem,
    moerder_calise_gain,
)
from ._ltr_derivatives import (
    cayley_transform,
    derivatives,
    eigen_factor,
    term_derivatives,
    term_values,
)

METHODS = ("barrier-newton", "lbfgs", "adam", "moerder-calise")
FORMULATIONS = ("margin", "shifted")
KKT_TOLERANCE = 1e-6


# --------------------------------------------------------------------------- smooth pieces


def _eigvals(M):
    """Eigenvalues for feasibility tests only (no derivative flows through them)."""
    return jnp.linalg.eigvals(jax.lax.stop_gradient(M))


def is_feasible(obj, G, margin, max_pole_magnitude):
    ev = _eigvals(closed_loop(obj.problem, G))
    ok = jnp.max(jnp.real(ev)) < -margin
    if max_pole_magnitude is not None:
        ok = ok & (jnp.max(jnp.abs(ev)) < max_pole_magnitude)
    return ok & jnp.all(jnp.isfinite(G))


def _barrier(problem, G, margin, max_pole_magnitude):
    n = problem.A_aug.shape[0]
    eye = jnp.eye(n)
    Ac = closed_loop(problem, G)
    X = solve_lyapunov(Ac + margin * eye, eye, check=False)
    b = jnp.log(jnp.trace(X))
    if max_pole_magnitude is not None:
        b = b + jnp.log(jnp.trace(solve_lyapunov(cayley_transform(Ac, max_pole_magnitude), eye, check=False)))
    return b


def _phi(problem, G, mu, formulation, margin, max_pole_magnitude):
    """phi(G, mu): J (J of the shifted loop for "shifted") plus mu times the barrier; inf where infeasible."""
    ok = is_feasible(problem, G, margin, max_pole_magnitude)
    # Infeasible points are mapped to a fixed stable loop before the solves so
    # that no NaN is produced; their value is then replaced by inf.
    Gs = jnp.where(ok, G, jax.lax.stop_gradient(problem.G_safe))
    if formulation == "shifted":
        value = ltr_cost(problem.problem, Gs, shift=margin, check=False)
        if max_pole_magnitude is not None:
            value = value + mu * _barrier(problem.problem, Gs, 0.0, max_pole_magnitude)
    else:
        value = ltr_cost(problem.problem, Gs, check=False) + mu * _barrier(
            problem.problem, Gs, margin, max_pole_magnitude)
    return jnp.where(ok & jnp.isfinite(value) & (value > 0), value, jnp.inf)


class Objective(eqx.Module):
    """The problem and a feasible gain (used in place of infeasible trial points)."""

    problem: LTRProblem
    G_safe: Array


def _autodiff_model(phi):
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
    ``derivatives(G, mu, aux) -> (phi, gradient, Hessian (k, k))``, the value
    repeated (the second phase may recompute it more accurately). Calling the
    model runs both.
    """

    value: Any = eqx.field(static=True)
    derivatives: Any = eqx.field(static=True)

    def __call__(self, G, mu):
        f, aux = self.value(G, mu)
        return self.derivatives(G, mu, aux)


def _as_model(model) -> _Model:
    """A `_Model`; a plain model(G, mu) -> (phi, gradient, Hessian) is evaluated whole in the first phase."""
    if isinstance(model, _Model):
        return model

    def value(G, mu):
        out = model(G, mu)
        return out[0], out

    return _Model(value, lambda G, mu, out: out)


def phi_model(obj, formulation, margin, max_pole_magnitude, solver="auto"):
    """The `_Model` of `_phi`, the same function (inf where infeasible).

    The derivatives are the closed forms of `jflex.design`: one
    eigendecomposition of the closed loop serves the feasibility test, J, the
    margin barrier and the pole-magnitude barrier (``solver``, see
    `jflex.design.derivatives`). The first phase
    (`jflex.design.term_values`) costs the eigendecomposition and one
    Lyapunov solve per term, about a third of the whole; the second
    (`term_derivatives`) adds the adjoint solves, the Hessians and, where the
    eigen basis is not accurate, the Kronecker fallback.
    """
    # The terms of `_phi`: J (shifted: at the margin) and the barriers of `_barrier` times mu (shifted: at margin 0).
    terms = (("cost", margin),) if formulation == "shifted" else (("cost", 0.0), ("log_trace", margin))
    if max_pole_magnitude is not None:
        terms = terms + ((("log_trace", 0.0),) if formulation == "shifted" else ()) + (
            ("cayley_log_trace", max_pole_magnitude),)

    def phi_of(values, mu, ok):
        f = values[0] + mu * sum(values[1:])
        return jnp.where(ok & jnp.isfinite(f) & (f > 0), f, jnp.inf)

    def value(G, mu):
        factor, ok = _factor_below(obj.problem, G, -margin)
        if max_pole_magnitude is not None:
            ok = ok & (jnp.max(jnp.abs(factor.lam)) < max_pole_magnitude)
        # Infeasible points are mapped to the feasible G_safe before the solves (no NaN); their value is inf.
        Gs, factor = jax.lax.cond(ok, lambda: (G, factor),
                                  lambda: (obj.G_safe, eigen_factor(closed_loop(obj.problem, obj.G_safe))))
        if solver == "kron":  # the reference: everything in the first phase
            parts = derivatives(obj.problem, Gs, terms, solver="kron")
            return phi_of(tuple(v for v, _, _ in parts), mu, ok), (Gs, factor, ok, parts)
        first = term_values(obj.problem, Gs, terms, factor)
        return phi_of(first.values, mu, ok), (Gs, factor, ok, first)

    def derivatives_of(G, mu, aux):
        Gs, factor, ok, first = aux
        parts = first if solver == "kron" else term_derivatives(obj.problem, Gs, terms, factor, first,
                                                                solver=solver, skip_fallback=~ok)
        (f, g, H), *barriers = parts
        for _, gb, Hb in barriers:
            g, H = g + mu * gb, H + mu * Hb
        return phi_of(tuple(v for v, _, _ in parts), mu, ok), g, H

    return _Model(value, derivatives_of)


# --------------------------------------------------------------------------- trust-region Newton


def _scaled_eigh(H, scale):
    """The eigendecomposition of the Hessian in the coordinates G / scale (symmetrised)."""
    s = scale.ravel()
    Hx = H * jnp.outer(s, s)
    return jnp.linalg.eigh(0.5 * (Hx + Hx.T))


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


def _trust_region_loop(model, *, mu_factor, mu_final, inner_tol, max_inner, max_iterations, max_stages):
    """(init, cond, body) of the interior-point / trust-region Newton loop on phi(G, mu).

    ``model(G, mu)`` returns (phi, grad phi, Hessian of phi as a (k, k) matrix),
    phi = inf at infeasible G; a `_Model` is evaluated in two phases: the value
    at every trial point, the derivatives only where it is accepted (about a
    quarter of the trial points is rejected). The state carries phi, its
    derivatives and the eigendecomposition of the scaled Hessian at the current
    iterate (a rejected step shrinks the region and reuses it): each iteration
    evaluates the model once, at the trial point, and again only when mu
    changes. Under vmap the conditionals become selects and every phase is
    computed.

    `barrier_newton_run` runs them in a `lax.while_loop` (jit-, vmap- and
    `lax.map`-compatible); `_barrier_newton_host` drives the same body from
    Python, `HOST_LOOP_CHUNK` iterations per compiled call (measured on CPU,
    jax 0.10.2, 300 iterations on the paper problem (2, 2): 0.43 s in one
    while loop, 0.49 s in chunks of 32, 0.78 s at one iteration per call).
    """

    def rescale(G):
        a = jnp.abs(G)
        return a + 1e-3 * jnp.max(a) + 1e-12

    model = _as_model(model)

    def init(G0, mu0):
        f, g, H = model(G0, mu0)
        scale = rescale(G0)
        return _TRState(
            G=G0, f=f, g=g, H=H, mu=jnp.asarray(mu0), radius=jnp.asarray(1.0), scale=scale,
            stage_iter=jnp.asarray(0), iterations=jnp.asarray(0), stage=jnp.asarray(0),
            stationarity=jnp.asarray(jnp.inf), stalled=jnp.asarray(False), eigh=_scaled_eigh(H, scale),
        )

    def cond(st):
        done = (st.stage >= max_stages) | (st.iterations >= max_iterations) | ~jnp.isfinite(st.f)
        return ~done

    def body(st):
        f = st.f
        s = st.scale.ravel()
        gx = st.g.ravel() * s
        Hx = st.H * jnp.outer(s, s)
        rs = jnp.linalg.norm(gx) / jnp.abs(f)
        p = _trust_region_step_eigh(gx, st.eigh, st.radius)
        G_new = st.G + (p * s).reshape(st.G.shape)
        f_new, aux = model.value(G_new, st.mu)
        pred = -(gx @ p + 0.5 * p @ Hx @ p)
        ratio = jnp.where(jnp.isfinite(f_new) & (pred > 0), (f - f_new) / pred, -1.0)
        # Next to a stationary point the predicted decrease falls below the rounding
        # of phi and the ratio is noise: the Newton step is then taken if phi does
        # not rise by more than its rounding (else the region would collapse there).
        noise = 100 * jnp.finfo(f.dtype).eps * jnp.abs(f)
        in_noise = jnp.isfinite(f_new) & (pred >= 0) & (pred <= noise) & (f_new <= f + noise)
        ratio = jnp.where(in_noise, 1.0, ratio)
        accept = (ratio > 1e-4) & ((f_new < f) | in_noise)
        pn = jnp.linalg.norm(p)
        radius = jnp.where(ratio < 0.25, 0.25 * jnp.minimum(pn, st.radius),
                           jnp.where((ratio > 0.75) & (pn > 0.99 * st.radius), jnp.minimum(2 * st.radius, 10.0), st.radius))
        G = jnp.where(accept, G_new, st.G)
        current = jax.lax.cond(accept, lambda: model.derivatives(G_new, st.mu, aux), lambda: (f, st.g, st.H))
        stalled = radius < 1e-13
        stage_done = (rs <= inner_tol) | (st.stage_iter + 1 >= max_inner) | stalled
        last_stage = st.mu * mu_factor < mu_final * jnp.abs(current[0])
        # A stalled stage ends the run: the barrier point is then within rounding of the margin.
        run_ends = last_stage | stalled | (st.stage + 1 >= max_stages) | (st.iterations + 1 >= max_iterations)
        new_mu = stage_done & ~run_ends
        next_mu = jnp.where(new_mu, st.mu * mu_factor, st.mu)
        next_stage = jnp.where(stage_done, jnp.where(last_stage | stalled, max_stages, st.stage + 1), st.stage)
        # (Under vmap this cond becomes a select: the model is then evaluated twice per iteration.)
        f_cur, g_cur, H_cur = jax.lax.cond(new_mu, lambda: model(G, next_mu), lambda: current)
        scale = jnp.where(stage_done, rescale(G), st.scale)
        eigh = jax.lax.cond(accept | stage_done, lambda: _scaled_eigh(H_cur, scale), lambda: st.eigh)
        return _TRState(
            G=G,
            f=f_cur,
            g=g_cur,
            H=H_cur,
            mu=next_mu,
            radius=jnp.where(stage_done, jnp.maximum(radius, 1.0), radius),
            scale=scale,
            stage_iter=jnp.where(stage_done, 0, st.stage_iter + 1),
            iterations=st.iterations + 1,
            stage=next_stage,
            stationarity=rs,
            stalled=stalled,
            eigh=eigh,
        )

    return init, cond, body


def barrier_newton_run(model, G0, mu0, **loop_options):
    """Interior-point / trust-region Newton loop in a `lax.while_loop` (jit- and vmap-compatible)."""
    init, cond, body = _trust_region_loop(model, **loop_options)
    return jax.lax.while_loop(cond, body, init(G0, mu0))


#: Iterations per compiled call of the host-driven loop.
HOST_LOOP_CHUNK = 32


@eqx.filter_jit
def _host_loop_init(make_model, args, G0, mu0, loop_options):
    init, cond, _ = _trust_region_loop(make_model(*args), **dict(loop_options))
    st = init(G0, mu0)
    return st, cond(st)


@eqx.filter_jit
def _host_loop_chunk(make_model, args, st, loop_options, chunk):
    """Up to ``chunk`` iterations in one compiled call; returns (state, cond, iterates, which ran)."""
    _, cond, body = _trust_region_loop(make_model(*args), **dict(loop_options))

    def step(st, _):
        go = cond(st)
        st = jax.lax.cond(go, body, lambda s: s, st)
        return st, (st.G, go)

    st, (Gs, ran) = jax.lax.scan(step, st, None, length=chunk)
    return st, cond(st), Gs, ran


def _barrier_newton_host(make_model, args, G0, mu0, loop_options, on_chunk=None):
    """The loop of `barrier_newton_run` driven from Python, `HOST_LOOP_CHUNK` iterations per compiled call.

    ``make_model(*args)`` returns model(G, mu) (see `_trust_region_loop`);
    ``args`` is a pytree (arrays traced, so a new problem of the same shapes
    does not recompile); ``loop_options`` a tuple of (name, value) pairs,
    ``max_iterations`` may be an array; ``on_chunk(began, iterates, ran)``, if
    given, is called after every call with the ``time.perf_counter()`` at which
    the call began, the chunk's iterates (chunk, p, q) and a mask of the
    iterations that ran.
    """
    st, go = _host_loop_init(make_model, args, G0, mu0, loop_options)
    while bool(go):
        began = time.perf_counter()
        st, go, Gs, ran = _host_loop_chunk(make_model, args, st, loop_options, HOST_LOOP_CHUNK)
        if on_chunk is not None:
            on_chunk(began, Gs, ran)
    return st


# --------------------------------------------------------------------------- stabilising start


def stabilising_start(
    problem: LTRProblem | Sequence[LTRProblem],
    G0: Float[ArrayLike, "p q"] | None = None,
    *,
    target_abscissa: float = -0.05,
    max_stages: int = 60,
    inner: int = 25,
) -> tuple[Float[Array, "p q"], bool]:
    """A gain whose closed loop has spectral abscissa below ``target_abscissa``.

    Shift continuation: for a bound c above the current abscissa, the smooth
    function log trace X_c, (A_c(G) - c I) X + X (.)^T + I = 0, finite iff
    alpha(A_c) < c and growing without bound as alpha -> c, is decreased by a
    few trust-region Newton steps; then c is moved down towards the new
    abscissa. G = 0 (the default start) has alpha = 0: the plant modes are
    undamped and P0 is nilpotent. Given several problems (one compensator for
    several configurations, as `jflex.multi_model_design` needs), the function
    is the sum of theirs and alpha the largest of their abscissae.

    Arguments:
        problem: the `LTRProblem`, or a sequence of them with the same structure.
        G0: starting gain (default zeros).
        target_abscissa: stop when alpha(A_c) < this value (for every problem).
        max_stages: number of shift updates at most.
        inner: trust-region steps per shift.

    Returns:
        (G, success).
    """
    problems = (problem,) if isinstance(problem, LTRProblem) else tuple(problem)
    if not problems or not all(isinstance(p, LTRProblem) for p in problems):
        raise ValueError("stabilising_start needs an LTRProblem or a non-empty sequence of them")
    kinds = {(p.structure.obs_indices, p.A_aug.shape, p.n_gains) for p in problems}
    if len(kinds) != 1:
        raise ValueError("stabilising_start: the problems must have the same structure and plant size, got "
                         f"(obs_indices, augmented shape, gain shape) {sorted(kinds)}")
    G = jnp.zeros(problems[0].n_gains) if G0 is None else _check_gain(problems[0], G0)

    def abscissa(G):
        return max(float(spectral_abscissa(closed_loop(p, G))) for p in problems)

    for _ in range(max_stages):
        alpha = abscissa(G)
        if alpha < target_abscissa:
            return G, True
        c = alpha + max(0.1 * abs(alpha), 0.05)
        G = _stabilise_stage(problems, G, jnp.asarray(c), inner)
    return G, abscissa(G) < target_abscissa


#: Spread of the log-normal perturbations of `perturbed_starts` (G * exp(spread * N(0, 1)) entrywise).
START_SPREAD = 0.5
#: Starting points of the default `design_compensator` call (the default start and 4 perturbations of it).
DEFAULT_STARTS = 5


def perturbed_starts(
    problem: LTRProblem,
    G0: Float[ArrayLike, "p q"],
    n: int,
    *,
    seed: int = 0,
    spread: float = START_SPREAD,
    target_abscissa: float = -0.05,
    max_pole_magnitude: float | None = None,
) -> Float[Array, "k p q"]:
    """G0 and up to n - 1 seeded log-normal perturbations of it, each made stabilising.

    Each perturbation G0 * exp(spread * N(0, 1)) (entrywise, numpy's
    ``default_rng(seed)``) is re-stabilised by `stabilising_start` (at most 30
    shift stages) and kept if its abscissa is below ``target_abscissa`` (and,
    if given, its poles inside ``max_pole_magnitude``); at most 4 n
    perturbations are tried. Not jit-compatible (a Python loop of
    `stabilising_start` calls, each compiled once per problem shape).

    Arguments:
        problem: the `LTRProblem`.
        G0: the first start (returned first, unchanged).
        n: the number of starts wanted (>= 1).
        seed: the seed of the perturbations.
        spread: standard deviation of log |G| of the perturbations.
        target_abscissa: the abscissa each start must clear.
        max_pole_magnitude: optional bound on every closed-loop |lambda| of a start.

    Returns:
        The starts, shape (k, p, q) with 1 <= k <= n (k < n only if too many
        perturbations failed to stabilise).
    """
    n = _check_start_count(n)
    base = _check_gain(problem, G0)
    found = _perturbations(problem, base, 4 * n, seed=seed, spread=spread, target_abscissa=target_abscissa,
                           max_pole_magnitude=max_pole_magnitude)
    return jnp.asarray(np.stack([np.asarray(base)] + list(itertools.islice(found, n - 1))))


def _check_start_count(n):
    if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 1):
        raise ValueError(f"starts must be an integer >= 1, got {n!r}")
    return int(n)


def _perturbations(problem, base, tries, *, seed, spread, target_abscissa, max_pole_magnitude):
    """The stabilised perturbations of `perturbed_starts`, one at a time (out of at most ``tries``)."""
    rng = np.random.default_rng(seed)
    for _ in range(tries):
        G, ok = stabilising_start(problem, np.asarray(base) * np.exp(spread * rng.normal(size=base.shape)),
                                  target_abscissa=target_abscissa, max_stages=30)
        if ok and max_pole_magnitude is not None:
            ok = float(jnp.max(jnp.abs(_eigvals(closed_loop(problem, G))))) < max_pole_magnitude
        if ok:
            yield jnp.asarray(G)


def _stabilise_model(problems, c):
    """model of sum_i log trace X_c,i, (A_c,i(G) - c I) X + X (.)^T + I = 0: finite iff every alpha_i < c (mu unused)."""

    def one(problem, G, _mu):
        factor, ok = _factor_below(problem, G, c)
        # At an infeasible trial point the derivatives are never used (its value is inf: rejected), and the
        # eigen-basis result is taken as it is (no Kronecker fallback there).
        (b, g, H), = derivatives(problem, G, (("log_trace", -c),), factor=factor, skip_fallback=~ok)
        return jnp.where(ok & jnp.isfinite(b), b, jnp.inf), g, H

    return sum_models([functools.partial(one, p) for p in problems])


def sum_models(models):
    """model(G, mu) -> the sums of the models' (value, gradient, Hessian); inf if any value is.

    A Python sum, not a vmap: a vmap of the models inside the optimiser's loop
    deadlocks on CPU with jaxlib 0.10.2 (batched LAPACK, see `jflex.gain_schedule`).
    """

    def model(G, mu):
        parts = [m(G, mu) for m in models]
        return tuple(sum(x[i] for x in parts) for i in range(3))

    return model


def _stabilise_stage(problems, G, c, inner):
    options = (("inner_tol", 1e-10), ("max_inner", inner), ("max_iterations", inner), ("max_stages", 1),
               ("mu_factor", 1.0), ("mu_final", 0.0))
    st = _barrier_newton_host(_stabilise_model, (problems, c), G, jnp.asarray(0.0), options)
    return st.G


# --------------------------------------------------------------------------- KKT measure


def _active_constraints(problem, G, margin, max_pole_magnitude, rel_tol):
    """Smooth spectral constraint functions c_i(G) <= 0 that are nearly active at G, with their values.

    The margin is c = alpha(A_c) + margin and the bound c = (max |lambda| - bound) / bound, unless the
    eigenvalue that carries it is about to coalesce with another (condition number above
    `DEFECTIVE_CONDITION`, where it is not differentiable) and forms a conjugate or real pair with it:
    then the pair's cluster constraints of `jflex.design` (`PAIR_CONSTRAINTS`,
    `FAST_PAIR_CONSTRAINTS`; each of the two counted if nearly active).
    """
    B, C = problem.B_aug, problem.C_aug

    def eigs(G):
        M = problem.A_aug - B @ G @ C
        return jax.lax.linalg.eig(M, compute_left_eigenvectors=False, compute_right_eigenvectors=False,
                                  enable_eigvec_derivs=True)[0]

    factor = eigen_factor(closed_loop(problem, G))
    ev = np.asarray(factor.lam)
    cond = np.asarray(eigenvalue_conditions(factor))
    k_margin, k_bound = (int(k) for k in _tracked(factor.lam))

    def cluster(kind, k, names, scale):
        """The cluster's nearly active constraints, or None if the eigenvalue is simple enough or no pair."""
        if cond[k] <= DEFECTIVE_CONDITION or not is_closed_pair(ev, kind):
            return None
        U = _pair_basis(factor, kind)
        out = []
        for name in names:
            def fn(G, name=name):
                return _cluster_values(problem, G, U, margin, max_pole_magnitude, (name,))[0]
            value = float(fn(G))
            if value > -rel_tol * scale:
                out.append((name, fn, value))
        return out

    fns = []
    alpha = float(np.max(ev.real))
    if alpha + margin > -rel_tol * max(margin, 1e-12):
        pair = cluster("slow", k_margin, PAIR_CONSTRAINTS, max(margin, 1e-12))
        fns.extend(pair if pair is not None else
                   [("margin", lambda G: jnp.max(jnp.real(eigs(G))) + margin, alpha + margin)])
    if max_pole_magnitude is not None:
        rad = float(np.max(np.abs(ev)))
        if rad - max_pole_magnitude > -rel_tol * max_pole_magnitude:
            pair = cluster("fast", k_bound, FAST_PAIR_CONSTRAINTS, 1.0)
            fns.extend(pair if pair is not None else
                       [("pole_magnitude",
                         lambda G: (jnp.max(jnp.abs(eigs(G))) - max_pole_magnitude) / max_pole_magnitude,
                         (rad - max_pole_magnitude) / max_pole_magnitude)])
    return fns


def kkt_residual(
    problem: LTRProblem,
    G: Float[ArrayLike, "p q"],
    *,
    margin: float = 0.01,
    max_pole_magnitude: float | None = None,
    active_tol: float = 1e-2,
    shift: float = 0.0,
) -> dict:
    """Relative KKT residual of the canonical problem at a feasible G.

        kkt = min_{nu >= 0} max( |G o (grad J + sum_i nu_i grad c_i)| / J,  sum_i nu_i |c_i| / J ),

    stationarity of the Lagrangian in relative coordinates and complementarity
    (nu_i c_i = 0), both relative to J. The constraints that may carry a
    multiplier are the spectral ones within ``active_tol`` of their bound
    (relative to the bound): c = alpha(A_c) + margin (in 1 / time) and, if
    given, c = (max |lambda| - max_pole_magnitude) / max_pole_magnitude. Their
    gradients come from the eigenvalue derivative (a simple rightmost eigenvalue
    or conjugate pair); where that eigenvalue is about to coalesce with another
    (condition number above `DEFECTIVE_CONDITION`, where it is not
    differentiable), the constraint is replaced by its pair's two cluster
    constraints (`jflex.design.PAIR_CONSTRAINTS`, `FAST_PAIR_CONSTRAINTS`),
    each with its own multiplier. The minimum is searched, not solved: for each support,
    the least-squares multipliers of stationarity, scaled by t in (0, 1] on a
    grid of 1000 (the maximum is convex along that ray), and nu = 0; so the
    value is an upper bound of the stated minimum. An interior-point end point
    3e-5 (in 1 / time, 0.3 % of the margin 0.01) inside the margin gets its
    multiplier and pays nu |c| for it. With no such constraint this is
    |G o grad J| / J.

    Returns:
        dict with ``kkt`` (the residual), ``stationarity`` (|G o grad J| / J),
        ``complementarity`` (sum nu_i |c_i| / J at the multipliers chosen),
        ``multipliers`` {name: nu}, ``active`` (names of the constraints considered).
    """
    G = _check_gain(problem, G)
    J, g = jax.value_and_grad(lambda G: ltr_cost(problem, G, shift=shift, check=False))(G)
    J = float(J)
    s = jnp.abs(G).ravel()
    gx = np.asarray(g).ravel() * np.asarray(s)
    fns = _active_constraints(problem, G, margin, max_pole_magnitude, active_tol) if shift == 0.0 else []
    names = [name for name, _, _ in fns]
    stationarity = float(np.linalg.norm(gx) / J)
    best = dict(kkt=stationarity, complementarity=0.0, nu=np.zeros(len(fns)))
    if fns:
        Acols = np.stack([np.asarray(jax.grad(fn)(G)).ravel() * np.asarray(s) for _, fn, _ in fns], axis=1)
        values = np.array([abs(c) for _, _, c in fns])
        # Non-negative least squares for at most two multipliers: try all supports.
        for mask in range(1, 2 ** len(fns)):
            idx = [i for i in range(len(fns)) if mask >> i & 1]
            nu_sub = np.linalg.lstsq(Acols[:, idx], -gx, rcond=None)[0]
            if np.all(nu_sub >= 0):
                nu_ls = np.zeros(len(fns))
                nu_ls[idx] = nu_sub
                # max(stationarity, complementarity) is convex along t nu_ls, t in [0, 1]: a fine grid.
                t = np.linspace(0.0, 1.0, 1001)[1:]
                comp = t * float(nu_ls @ values) / J
                res = np.maximum(np.linalg.norm(gx[:, None] + np.outer(Acols @ nu_ls, t), axis=0) / J, comp)
                k = int(np.argmin(res))
                if res[k] < best["kkt"]:
                    best = dict(kkt=float(res[k]), complementarity=float(comp[k]), nu=t[k] * nu_ls)
    return dict(kkt=best["kkt"], stationarity=stationarity, complementarity=best["complementarity"],
                multipliers=dict(zip(names, best["nu"].tolist())), active=names)


# --------------------------------------------------------------------------- result


class CompensatorDesign(eqx.Module):
    """Result of `design_compensator`.

    Attributes:
        N, P_w: the compensator gains (p x r, p x m) of eq. (17c).
        G: [N P_w].
        cost: J(G) of eq. (21) with the paper's X0~ (unshifted, for every formulation),
            checked by an independent Lyapunov solve (see ``cost_check``).
        grad_norm: the relative KKT residual of `kkt_residual`: stationarity
            |G o (grad J + nu grad c)| / J and complementarity nu |c| / J
            (|G o grad J| / J when no constraint is near its bound).
        stationarity: |G o grad J| / J.
        complementarity: sum nu_i |c_i| / J at the multipliers of ``grad_norm``.
        iterations: iterations of the method.
        wall_time_s: wall-clock time of the call (including compilation).
        converged: whether grad_norm <= tol with a feasible G.
        message: what happened, in words.
        method, formulation, stability_margin, max_pole_magnitude, rho.
        spectral_abscissa: max Re lambda(A_c).
        max_pole: max |lambda(A_c)|.
        multipliers: the KKT multipliers of the active constraints.
        cost_check: the independent check of the cost (two solvers, residuals).
        history: method dependent: for barrier-newton a dict (``final_mu``,
            ``inner_stationarity``, ``continuation`` stages; with several runs
            ``runs`` (start, plan, cost, iterations of each; starts counted from
            0, the given start) and ``best_run``; ``polish``; ``iterates`` if
            recorded); for optax the (mu, cost) of each stage; for
            Moerder-Calise the costs of the iterations (with several starts:
            a dict with that ``trace``, ``runs`` and ``best_run``).
        structure: the problem's `CompensatorStructure` (so that the design alone
            defines the controller, e.g. for `jflex.sweep`).
    """

    N: Any
    P_w: Any
    G: Any
    cost: float
    grad_norm: float
    stationarity: float
    complementarity: float
    iterations: int
    wall_time_s: float
    converged: bool
    message: str
    method: str
    formulation: str
    stability_margin: float
    max_pole_magnitude: Any
    rho: float
    spectral_abscissa: float
    max_pole: float
    multipliers: dict
    cost_check: dict
    history: Any = None
    structure: Any = eqx.field(static=True, default=None)


def _finalise(problem, G, *, method, formulation, margin, max_pole_magnitude, iterations, t0, tol, notes, history):
    G = jnp.asarray(G)
    N, P_w = problem.structure.split(G)
    ev = np.linalg.eigvals(np.asarray(closed_loop(problem, G)))
    alpha = float(np.max(ev.real))
    rad = float(np.max(np.abs(ev)))
    feasible = bool(np.all(np.isfinite(np.asarray(G)))) and alpha < 0
    if formulation == "margin":
        feasible = feasible and alpha <= -margin * (1 - 1e-9)
    if max_pole_magnitude is not None:
        feasible = feasible and rad <= max_pole_magnitude * (1 + 1e-9)
    if feasible:
        check = cost_check(problem, G)
        shift = margin if formulation == "shifted" else 0.0
        kkt = kkt_residual(problem, G, margin=margin, max_pole_magnitude=max_pole_magnitude, shift=shift)
        cost = check["cost"]
        trustworthy = (abs(check["cost_sign"] - cost) <= 1e-6 * abs(cost) and check["residual_L"] < 1e-8
                       and cost > 0)
    else:
        check, kkt, cost, trustworthy = {}, dict(kkt=np.inf, stationarity=np.inf, complementarity=np.inf,
                                                   multipliers={}, active=[]), np.inf, False
    converged = feasible and trustworthy and kkt["kkt"] <= tol
    parts = []
    if not feasible:
        parts.append(f"infeasible: spectral abscissa {alpha:.4g} (margin {margin}), max |pole| {rad:.4g}")
    elif not trustworthy:
        parts.append(f"cost not trustworthy: kron {check['cost']:.10g} vs sign {check['cost_sign']:.10g}, "
                     f"residual {check['residual_L']:.2e}")
    if feasible:
        word = "converged" if converged else "NOT converged"
        parts.append(f"{word}: relative KKT residual {kkt['kkt']:.2e} (tol {tol:.0e}), active {kkt['active'] or 'none'}")
    parts.extend(notes)
    return CompensatorDesign(
        N=N, P_w=P_w, G=G, cost=float(cost), grad_norm=float(kkt["kkt"]), stationarity=float(kkt["stationarity"]),
        complementarity=float(kkt["complementarity"]),
        iterations=int(iterations), wall_time_s=time.perf_counter() - t0, converged=bool(converged),
        message="; ".join(parts), method=method, formulation=formulation, stability_margin=float(margin),
        max_pole_magnitude=max_pole_magnitude, rho=float(problem.rho), spectral_abscissa=alpha, max_pole=rad,
        multipliers=kkt["multipliers"], cost_check=check, history=history, structure=problem.structure,
    )


# --------------------------------------------------------------------------- methods


BARRIER_DEFAULTS = dict(mu0=1e-4, mu_factor=0.2, mu_final=1e-10, inner_tol=1e-9, max_inner=60,
                         max_iterations=1500, max_stages=200)

#: The runs of the default ``rho_continuation="portfolio"``, each from the same start: (continuation, mu0),
#: plain Newton at the problem's rho and the rho continuation, each at two barrier weights mu0 (times J0).
#: No run is best everywhere (`benchmarks/bench_optimisers.py`; the model's own q2 = 0 problem (1, 3)):
#: plain Newton at 1e-4 J0 reaches a given cost first (scipy's final J 15.5x sooner than scipy on the
#: paper problem); plain at 1e-2 J0 ends lowest on the paper problem (2, 2) (J 14.50-15.07 from 9 of
#: 16 starts); the continuation at 1e-4 J0 ends lowest on the model's own problem (30.9, against 48.7
#: at 1e-2 J0 and 33.9 and 65.7 for the plain runs); at 1e-2 J0 it ends lowest on most of 20 random
#: fast subsystems (median J 21.2 against 23.5 at 1e-4 J0).
DEFAULT_PORTFOLIO = ((False, 1e-4), (False, 1e-2), (True, 1e-4), (True, 1e-2))


def _barrier_options(options):
    unknown = set(options) - set(BARRIER_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown options for barrier-newton: {sorted(unknown)}")
    return {**BARRIER_DEFAULTS, **options}


def _run_barrier_newton(obj, G0, formulation, margin, max_pole_magnitude, options, on_chunk=None):
    opts = _barrier_options(options)
    mu0 = opts["mu0"] * ltr_cost(obj.problem, G0, check=False)
    loop_options = tuple(sorted((k, v) for k, v in opts.items() if k not in ("mu0", "max_iterations")))
    # max_iterations traced: a new budget does not recompile.
    loop_options += (("max_iterations", jnp.asarray(opts["max_iterations"])),)
    st = _barrier_newton_host(phi_model, (obj, formulation, margin, max_pole_magnitude), G0, mu0, loop_options,
                              on_chunk)
    notes = []
    if bool(st.stalled):
        notes.append(f"stopped: trust region collapsed at barrier weight mu = {float(st.mu):.2e} "
                     "(the quadratic model no longer predicts the barrier near the margin)")
    if int(st.iterations) >= opts["max_iterations"]:
        notes.append("iteration limit reached")
    return st.G, int(st.iterations), notes, dict(final_mu=float(st.mu), inner_stationarity=float(st.stationarity))


_OPTAX_DEFAULTS = dict(mu0=1e-2, mu_factor=0.2, mu_final=1e-10, steps_per_stage=None, learning_rate=1e-3)


def _optax_parts(obj, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate):
    if which == "lbfgs":
        opt = optax.lbfgs(memory_size=20, linesearch=optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=40, store_grad=True))
    else:
        opt = optax.adam(learning_rate)
    f = lambda x: _phi(obj, x * scale, mu, formulation, margin, max_pole_magnitude)  # noqa: E731
    return opt, f


@eqx.filter_jit
def _optax_init(obj, x, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate):
    opt, f = _optax_parts(obj, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate)
    return opt.init(x), f(x)


@eqx.filter_jit
def _optax_step(obj, x, state, fx, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate):
    """One optimiser step on phi_mu(x * scale); a step to a non-finite value (destabilising) is rejected."""
    opt, f = _optax_parts(obj, scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate)
    if which == "lbfgs":
        value, grad = optax.value_and_grad_from_state(f)(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=f)
    else:
        value, grad = jax.value_and_grad(f)(x)
        updates, state = opt.update(grad, state, x)
    x_new = optax.apply_updates(x, updates)
    f_new = f(x_new)
    ok = jnp.isfinite(f_new) & jnp.all(jnp.isfinite(x_new))
    return jnp.where(ok, x_new, x), state, jnp.where(ok, f_new, fx)


def _optax_stage(obj, x, scale, mu, formulation, margin, max_pole_magnitude, which, steps, learning_rate):
    """`steps` optimiser steps on phi_mu(x * scale) from x, driven from Python, one jitted step per call."""
    args = (scale, mu, formulation, margin, max_pole_magnitude, which, learning_rate)
    state, fx = _optax_init(obj, x, *args)
    for _ in range(steps):
        x, state, fx = _optax_step(obj, x, state, fx, *args)
    return x, fx


def _run_optax(obj, G0, formulation, margin, max_pole_magnitude, options, which):
    """optax L-BFGS (backtracking line search) or Adam on phi_mu, in coordinates relative to G0."""
    unknown = set(options) - set(_OPTAX_DEFAULTS)
    if unknown:
        raise ValueError(f"unknown options for {which}: {sorted(unknown)}")
    o = {**_OPTAX_DEFAULTS, **options}
    steps = o["steps_per_stage"] or (200 if which == "lbfgs" else 500)
    scale = jnp.abs(G0) + 1e-3 * jnp.max(jnp.abs(G0))
    mu = o["mu0"] * float(ltr_cost(obj.problem, G0, check=False))
    x = G0 / scale  # x * scale is exactly G0
    history, iterations = [], 0
    while True:
        x, fx = _optax_stage(obj, x, scale, jnp.asarray(mu), formulation, margin, max_pole_magnitude, which,
                             steps, o["learning_rate"])
        iterations += steps
        history.append((float(mu), float(fx)))
        if mu * o["mu_factor"] < o["mu_final"] * abs(float(fx)) or not np.isfinite(float(fx)):
            break
        mu *= o["mu_factor"]
    return x * scale, iterations, [], history


@eqx.filter_jit
def _mc_direction(problem, G):
    """G_MC(G) - G, the Moerder-Calise step. This and the two below are `moerder_calise`'s compiled pieces, at
    module level so that they compile once per shape, not once per problem."""
    return moerder_calise_gain(problem, G) - G


@eqx.filter_jit
def _mc_spectrum(problem, G):
    """(spectral abscissa, largest pole magnitude) of the closed loop."""
    A_c = closed_loop(problem, G)
    return spectral_abscissa(A_c), jnp.max(jnp.abs(_eigvals(A_c)))


@eqx.filter_jit
def _mc_cost(problem, G):
    return ltr_cost(problem, G, check=False)


def moerder_calise(
    problem: LTRProblem,
    G0: Float[ArrayLike, "p q"],
    *,
    margin: float = 0.01,
    max_pole_magnitude: float | None = None,
    max_iterations: int = 2000,
    tol: float = 1e-12,
) -> tuple[Float[Array, "p q"], int, list]:
    """The Moerder-Calise (1985) fixed-point iteration on J, with a feasibility-keeping step.

    G <- G + t (G_MC(G) - G), with G_MC = R^-1 B~^T S L C~^T (C~ L C~^T)^-1
    (the gain solving eq. 22c for S, L frozen at G), t halved from 1 until the
    loop keeps its margin (and, if ``max_pole_magnitude`` is given, every pole
    within it) and J decreases. Stops when the relative decrease of J falls
    below ``tol`` or no step is accepted.

    Returns:
        (G, iterations, history of J).
    """
    G = _check_gain(problem, G0)
    J = float(_mc_cost(problem, G))
    history = [J]
    k = 0
    for k in range(1, max_iterations + 1):
        D = _mc_direction(problem, G)
        t, accepted = 1.0, False
        while t > 1e-12:
            Gn = G + t * D
            alpha, radius = (float(x) for x in _mc_spectrum(problem, Gn))
            if alpha < -margin and (max_pole_magnitude is None or radius <= max_pole_magnitude):
                Jn = float(_mc_cost(problem, Gn))
                if np.isfinite(Jn) and 0 < Jn < J:
                    accepted = True
                    break
            t *= 0.5
        if not accepted:
            break
        rel = (J - Jn) / J
        G, J = Gn, Jn
        history.append(J)
        if rel < tol:
            break
    return G, k, history


def moerder_calise_fixed_point_test(
    problem: LTRProblem, G: Float[ArrayLike, "p q"], *, margin: float = 0.01, max_pole_magnitude: float | None = None
) -> float:
    """Relative change of J after one safeguarded Moerder-Calise step from G.

    At a stationary point the Moerder-Calise gain equals G and J does not move;
    at a KKT point on the margin (or on the pole-magnitude bound, if given)
    the step is blocked by the constraint. A value below 1e-6 says that G is a
    fixed point of the iteration (issue 5).
    """
    G = _check_gain(problem, G)
    J0 = float(ltr_cost(problem, G, check=False))
    G1, _, history = moerder_calise(problem, G, margin=margin, max_pole_magnitude=max_pole_magnitude,
                                    max_iterations=1)
    return abs(history[-1] - J0) / J0


#: Iteration budget of each intermediate stage of the rho continuation.
CONTINUATION_STAGE_ITERATIONS = 200


def _resolve_rho_continuation(rho_continuation, method, G0_given):
    """The plan for ``rho_continuation=None``: "portfolio" without G0 for barrier-newton, else False."""
    if rho_continuation is None:
        return "portfolio" if method == "barrier-newton" and not G0_given else False
    if isinstance(rho_continuation, str) and rho_continuation != "portfolio":
        raise ValueError(
            f"rho_continuation must be a bool, 'portfolio' or a tuple of rho values, got {rho_continuation!r}")
    return rho_continuation


#: The polishing run of `design_compensator` (``polish``): barrier Newton from the best end point, at the
#: small barrier weights only (mu0 1e-8 J, then the schedule's factor 0.2 down to mu_final 1e-10 J:
#: three stages), 300 iterations per stage. Paper problem (1, 3), the best of 20 runs at J 16.17 with
#: a relative KKT residual of 7.5: J 15.30, KKT 3.9e-2 after 900 iterations (0.3 s).
POLISH_OPTIONS = dict(mu0=1e-8, max_inner=300, max_iterations=900)


def _history_dict(history):
    """A run's history as a dict (the list of an optax or Moerder-Calise run becomes its ``trace``)."""
    return history if isinstance(history, dict) else dict(trace=history)


def _word_of(formulation):
    return "J of the shifted loop" if formulation == "shifted" else "J"


def _resolve_polish(polish, method, G0_given):
    """``polish=None``: True for barrier-newton without G0 (the default call), else False."""
    if polish is None:
        return method == "barrier-newton" and not G0_given
    if polish and method != "barrier-newton":
        raise ValueError(f"polish is implemented for method 'barrier-newton' only, not {method!r}")
    return bool(polish)


def _resolve_active_set(active_set, method, formulation, max_pole_magnitude):
    """``active_set=None``: True for barrier-newton on the margin formulation with a pole-magnitude bound."""
    if active_set is None:
        return method == "barrier-newton" and formulation == "margin" and max_pole_magnitude is not None
    if active_set and (method != "barrier-newton" or formulation != "margin"):
        raise ValueError("active_set is implemented for method 'barrier-newton' on the margin formulation only, "
                         f"not {method!r} on {formulation!r}")
    return bool(active_set)


#: Rounds of the active-set phase (each a face run with the active set updated after the last).
ACTIVE_SET_ROUNDS = 6

#: The condition number of an eigenvalue above which it is taken to be about to coalesce with another.
DEFECTIVE_CONDITION = 1e4

#: The face stationarity below which a constraint with a negative multiplier is released.
RELEASE_STATIONARITY = 1e-4


def _describe_round(r):
    """One round of the active-set phase in words."""
    if "error" in r:
        return f"face of {', '.join(r['active'])} not run: {r['error']}"
    text = f"face of {', '.join(r['active'])}: {r['iterations']} iterations, stationarity {r['stationarity']:.2e}"
    negative = [name for name, nu in r["multipliers"].items() if nu < 0]
    if r["stationarity"] <= FACE_TOLERANCE and negative:
        return text + f" with a negative multiplier ({', '.join(negative)}: released)"
    singles = {k: v for k, v in r["eigenvalue_condition"].items() if k in SINGLE_CONSTRAINTS}
    if r["stalled"] and not singles:
        return text + " (trust region collapsed)"
    if r["stalled"]:
        worst = max(singles, key=singles.get)
        cond = singles[worst]
        text += " (trust region collapsed"
        if cond > DEFECTIVE_CONDITION:
            text += (f"; the eigenvalue of the {worst} constraint has condition number {cond:.1e}: it is about to "
                     "coalesce with another, where that constraint is not smooth")
        text += ")"
    return text


def _active_set_phase(problem, G, margin, max_pole_magnitude):
    """The final active-set phase of `design_compensator` (its ``active_set``).

    Returns:
        (G, iterations, notes, history record). G is the face's end point if its J is not higher.
    """
    names = _active_constraints(problem, G, margin, max_pole_magnitude, 1e-2)
    active = tuple(name for name, _, _ in names)
    if not active:
        return G, 0, ["active-set phase: no constraint within 1e-2 of its bound, not run"], dict(rounds=[])
    cost_before = float(ltr_cost(problem, G, check=False))
    rounds, point, iterations, restarted = [], G, 0, False
    for _ in range(ACTIVE_SET_ROUNDS):
        try:
            face = face_newton(problem, point, margin=margin, max_pole_magnitude=max_pole_magnitude, active=active)
        except ValueError as err:  # a pair that is no conjugate or real pair: no cluster to hold
            rounds.append(dict(active=list(active), error=str(err)))
            break
        iterations += face.iterations
        rounds.append(dict(active=list(active), cost=face.cost, stationarity=face.stationarity,
                           multipliers=face.multipliers, iterations=face.iterations, stalled=face.stalled,
                           eigenvalue_condition=face.eigenvalue_condition, wall_time_s=face.wall_time_s))
        point = face.G
        if face.converged:
            break
        # Drop the constraints whose multiplier is negative, add those that became active on the way; a margin
        # or bound eigenvalue about to coalesce with another (the face method stalls there) becomes its pair's
        # cluster.
        # A constraint held on one eigenvalue this round keeps that form unless switched here, one held on its
        # pair keeps that form.
        near = {name for name, _, _ in _active_constraints(problem, point, margin, max_pole_magnitude, 1e-2)}
        # Least-squares multipliers away from stationarity swing in sign (paper problem (2, 2): -26 to +18
        # during the descent); a constraint is released only where the face is nearly stationary.
        released = face.stationarity <= RELEASE_STATIONARITY
        keep = {name for name in active if face.multipliers[name] >= 0 or not released}
        for single, cluster in CLUSTER_FORMS:
            if single in active:
                near -= set(cluster)  # switched below, if at all
            if set(cluster) & set(active):
                near.discard(single)
            if face.stalled and single in active and face.eigenvalue_condition[single] > DEFECTIVE_CONDITION:
                keep = (keep - {single}) | set(cluster)
        keep |= near
        new = tuple(name for name in FACE_CONSTRAINTS if name in keep)
        if not new:
            break
        if new == active:
            # A collapsed trust region on an unchanged face: restart it once from the end point (the collapse
            # can come from a run of rejected steps that a fresh radius gets past), else stop.
            if not face.stalled or restarted:
                break
            restarted = True
        else:
            restarted = False
        active = new
    cost_after = float(ltr_cost(problem, point, check=False))
    kept = bool(np.isfinite(cost_after) and cost_after <= cost_before * (1 + 1e-12))
    notes = ["active-set phase: " + "; then ".join(_describe_round(r) for r in rounds)
        + f"; J {cost_before:.8g} -> {cost_after:.8g}" + ("" if kept else ", not kept")]
    record = dict(rounds=rounds, cost_before=cost_before, cost_after=cost_after, kept=kept)
    return (point if kept else G), iterations, notes, record


def _resolve_starts(starts, method, G0_given):
    """The number of starting points for ``starts=None``: `DEFAULT_STARTS` for barrier-newton without G0, else 1."""
    if starts is None:
        return DEFAULT_STARTS if method == "barrier-newton" and not G0_given else 1
    return _check_start_count(starts)


def _portfolio_runs(rho_continuation, rhos, options):
    """(continuation rhos, options) of each run: the `DEFAULT_PORTFOLIO` for "portfolio", else one run.

    A ``mu0`` the caller gave replaces the portfolio's; runs that become identical are run once.
    """
    if not isinstance(rho_continuation, str):
        return [(rhos, options)]
    runs = []
    for continued, mu0 in DEFAULT_PORTFOLIO:
        run = (rhos if continued else (), {**options, "mu0": options.get("mu0", mu0)})
        if run not in runs:
            runs.append(run)
    return runs


def _continuation_rhos(problem, method, rho_continuation):
    """The control weights of the intermediate continuation stages (the problem's own rho excluded)."""
    if rho_continuation is False:
        return ()
    if method != "barrier-newton":
        raise ValueError(f"rho_continuation is implemented for method 'barrier-newton' only, not {method!r}")
    rho = float(problem.rho)
    if rho_continuation is True or isinstance(rho_continuation, str):
        rhos = [10.0**k for k in range(0, int(np.floor(np.log10(rho))) - 1, -1)]
    else:
        rhos = [float(r) for r in rho_continuation]
        if any(not np.isfinite(r) or r <= 0 for r in rhos) or any(a <= b for a, b in zip(rhos, rhos[1:])):
            raise ValueError(f"rho_continuation must be positive and strictly decreasing, got {rho_continuation!r}")
    return tuple(r for r in rhos if r > rho * (1 + 1e-12))


def _continued_barrier_newton(problem, G0, rhos, formulation, margin, max_pole_magnitude, options, on_chunk):
    """Barrier Newton at the control weights ``rhos`` (each warm-starting the next), then at the problem's rho.

    Returns:
        (G, iterations of all stages, notes, history of the last run with history["continuation"]
        listing the stages).
    """
    stages, iterations = [], 0
    for rho in rhos:
        stage_problem = ltr_problem(problem.A, problem.B, problem.C, problem.K_full, problem.structure.obs_indices, rho)
        stage_options = {**options, "max_iterations": min(options.get("max_iterations", 10**9),
                                                           CONTINUATION_STAGE_ITERATIONS)}
        G0, its, _, _ = _run_barrier_newton(Objective(stage_problem, jnp.asarray(G0)), G0, formulation, margin,
                                            max_pole_magnitude, stage_options, on_chunk)
        iterations += its
        stages.append(dict(rho=float(rho), cost=float(ltr_cost(stage_problem, G0, check=False)), iterations=its))
    notes = ["rho continuation " + ", ".join(f"{s['rho']:g} (J {s['cost']:.4g})" for s in stages)] if rhos else []
    G, its, more, history = _run_barrier_newton(Objective(problem, jnp.asarray(G0)), G0, formulation, margin,
                                                max_pole_magnitude, options, on_chunk)
    return G, iterations + its, notes + more, dict(history, continuation=stages)


def design_compensator(
    problem: LTRProblem,
    method: str | None = None,
    G0: Float[ArrayLike, "p q"] | None = None,
    *,
    formulation: str = "margin",
    margin: float = 0.01,
    max_pole_magnitude: float | None = None,
    tol: float = KKT_TOLERANCE,
    rho_continuation: bool | str | tuple[float, ...] | None = None,
    starts: int | None = None,
    start_seed: int = 0,
    polish: bool | None = None,
    active_set: bool | None = None,
    record_iterates: bool = False,
    **options,
) -> CompensatorDesign:
    """Design the fixed-order LTR compensator (paper Section 3).

    Arguments:
        problem: the `LTRProblem` of `ltr_problem`.
        method: "barrier-newton" (default: interior point with trust-region
            Newton steps on the exact Hessian), "lbfgs" (optax L-BFGS with a
            backtracking line search), "adam" (optax Adam) or "moerder-calise"
            (the fixed-point iteration of Moerder and Calise 1985).
        G0: a starting gain [N P_w]; it must satisfy the constraints (a
            ``ValueError`` otherwise). Default: `stabilising_start` from G = 0.
        formulation: "margin" (canonical: min J s.t. alpha(A_c) <= -margin) or
            "shifted" (min J of the loop A_c + margin I, prescribed degree of
            stability; the reported ``cost`` is still the unshifted J).
        margin: the stability margin 0.01 (fast time scale), or the shift delta.
        max_pole_magnitude: optional bound on every closed-loop |lambda| (a
            bandwidth limit, see the README: without it the canonical problem
            can have no minimiser, its infimum reached as a compensator pole
            runs to -inf).
        tol: KKT tolerance (relative, 1e-6).
        rho_continuation: solve the problem first for larger control weights
            and warm-start each from the last (barrier-newton only): a tuple of
            rho values (decreasing, each above the problem's rho), True for
            1, 1e-1, ... (decades down to the problem's rho), False for none,
            or "portfolio": the runs of `DEFAULT_PORTFOLIO` from the same start
            (plain Newton and the decades, each at mu0 = 1e-4 J0 and at
            1e-2 J0), keeping the lowest J (every run's cost in
            ``history["runs"]``, and in ``message`` for one start). Default (None): "portfolio" when G0 is
            None and the method is barrier-newton, False otherwise. The runs
            end in different valleys (paper problem (2, 2), 16 starts: plain
            at 1e-2 J0 reaches J 14.50-15.07 from 9 of them, the continuation
            15.5-16.3 from 13) and plain Newton at 1e-4 J0 reaches a given
            cost first (`benchmarks/bench_optimisers.py`). With "portfolio",
            ``max_iterations`` applies to each run, ``iterations`` is their
            sum and the recorded iterates are those of all runs in order (the
            last one is the returned G only if the last run won).
            Each continuation stage runs at most ``CONTINUATION_STAGE_ITERATIONS``.
        starts: the number of starting points (multi-start): the start (G0,
            or the default start) and ``starts - 1`` seeded log-normal
            perturbations of it (`perturbed_starts`), each run with every run
            of the plan above, keeping the lowest J over all. Default (None):
            `DEFAULT_STARTS` (5) for barrier-newton when G0 is None, 1
            otherwise. From one start
            the lowest known minimum is often missed (paper problem (2, 2):
            the default start's four runs end at J 16.02 to 24.1, the best
            runs from its four perturbations at 15.99, 14.59, 14.57 and
            15.98); ``iterations`` sums
            all runs, ``history["runs"]`` lists each run's start and cost.
        start_seed: the seed of the perturbed starts.
        polish: barrier-newton only: after all runs, one more run from the
            best end point at the small barrier weights (`POLISH_OPTIONS`,
            which replace the call's mu0, max_inner and max_iterations for
            it), kept if its J is not higher. Default (None): True when G0 is
            None. With ``record_iterates`` its iterates are recorded even if
            it is not kept.
        active_set: barrier-newton, margin formulation only: a final phase
            that holds the constraints active at the end point (within 1e-2
            of their bound) as equalities and runs trust-region Newton on that
            face with the exact Hessian of the Lagrangian
            (`jflex.design.face_newton`, at most
            `jflex.design.ACTIVE_SET_MAX_ITERATIONS` iterations), in up
            to `ACTIVE_SET_ROUNDS` rounds: after a round that did not converge,
            a constraint whose multiplier ended negative on a nearly stationary
            face (`RELEASE_STATIONARITY`) is dropped, one that
            became active is added, a face whose trust region collapsed with
            nothing to change is restarted once, and a margin eigenvalue about to coalesce
            with another (condition number above `DEFECTIVE_CONDITION`, where
            the face method stalls) is replaced by the pair's cluster
            constraints (`jflex.design.PAIR_CONSTRAINTS`), and likewise a
            bound eigenvalue by the largest pair's
            (`jflex.design.FAST_PAIR_CONSTRAINTS`); the result is kept if
            J is not higher. It reaches the KKT point that the
            interior point only approaches (paper problem, bound 1000: (2, 2)
            relative KKT residual 9e-5 -> 1.1e-7 in 3395 iterations, 4.6 s
            with compilation; (1, 3) 1.5e-2 -> 5.8e-8 in three rounds, the
            last on the pair's constraints).
            Default (None): True when ``max_pole_magnitude`` is given. Without
            the bound it is off: on the paper problem the margin's face holds
            no minimiser in the valley found (J falls while the gains and the
            fastest pole grow without bound; README).
        record_iterates: barrier-newton only: keep every iterate, as
            ``history["iterates"]``, a list of (seconds since the call began, G)
            (for time-to-target benchmarks; the costs are not evaluated during
            the run). The loop runs `HOST_LOOP_CHUNK` iterations per compiled
            call; each iterate gets its share of its chunk's wall time.
        options: method options (mu0, mu_factor, mu_final, inner_tol,
            max_inner, max_iterations for the interior point; steps_per_stage,
            learning_rate for optax; max_iterations for Moerder-Calise).

    Returns:
        A `CompensatorDesign`; ``converged`` is False (and ``message`` says why)
        unless a feasible KKT point within ``tol`` was reached with a cost that
        an independent solve confirms.
    """
    t0 = time.perf_counter()
    method = "barrier-newton" if method is None else method
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if formulation not in FORMULATIONS:
        raise ValueError(f"formulation must be one of {FORMULATIONS}, got {formulation!r}")
    if not margin >= 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    G0_given = G0 is not None
    rho_continuation = _resolve_rho_continuation(rho_continuation, method, G0_given)
    rhos = _continuation_rhos(problem, method, rho_continuation)
    if record_iterates and method != "barrier-newton":
        raise ValueError(f"record_iterates is implemented for method 'barrier-newton' only, not {method!r}")
    n_starts = _resolve_starts(starts, method, G0_given)
    do_polish = _resolve_polish(polish, method, G0_given)
    do_active_set = _resolve_active_set(active_set, method, formulation, max_pole_magnitude)
    if method == "moerder-calise" and formulation != "margin":
        raise ValueError("moerder-calise runs on the margin formulation only")
    start_abscissa = -max(5 * margin, 0.05)  # of the default start and of the perturbed starts
    notes = []
    if G0 is None:
        G0, ok = stabilising_start(problem, target_abscissa=start_abscissa)
        if not ok:
            raise RuntimeError("stabilising_start failed to find a gain with the required margin")
        notes.append("start: stabilising_start from G = 0")
    else:
        G0 = _check_gain(problem, G0)
        ev = np.linalg.eigvals(np.asarray(closed_loop(problem, G0)))
        if not np.max(ev.real) < -margin:
            raise ValueError(
                f"G0 does not stabilise the augmented loop with margin {margin}: spectral abscissa {np.max(ev.real):.6g}"
            )
        if max_pole_magnitude is not None and not np.max(np.abs(ev)) < max_pole_magnitude:
            raise ValueError(f"G0 has a closed-loop pole of magnitude {np.max(np.abs(ev)):.6g} > {max_pole_magnitude}")
    # The perturbed starts are made one at a time, after the runs from the starts before them (so that
    # the first run's iterates are timed from the call, as a single-start call's are).
    perturbations = _perturbations(problem, G0, 4 * n_starts, seed=start_seed, spread=START_SPREAD,
                                   target_abscissa=start_abscissa, max_pole_magnitude=max_pole_magnitude)
    start_points = itertools.islice(itertools.chain([G0], perturbations), n_starts)
    iterates = []

    def record(began, Gs, ran):
        # A chunk's iterations run in one compiled call: its wall time is spread evenly over them.
        start, now = began - t0, time.perf_counter() - t0
        Gs = np.asarray(Gs)[np.asarray(ran)]
        for k, G in enumerate(Gs):
            iterates.append((start + (now - start) * (k + 1) / len(Gs), G))

    on_chunk = record if record_iterates else None
    plans = _portfolio_runs(rho_continuation, rhos, options) if method == "barrier-newton" else [((), options)]
    runs = []  # one dict per (start, plan), in the order they ran
    obj0 = Objective(problem, jnp.asarray(G0))
    n_started = 0
    for i, S in enumerate(start_points):
        S = jnp.asarray(S)
        n_started += 1
        for plan, run_options in plans:
            if method == "barrier-newton":
                G, its, more, hist = _continued_barrier_newton(problem, S, plan, formulation, margin,
                                                               max_pole_magnitude, run_options, on_chunk)
            elif method in ("lbfgs", "adam"):
                G, its, more, hist = _run_optax(Objective(problem, S), S, formulation, margin, max_pole_magnitude,
                                                run_options, method)
            else:
                G, its, hist = moerder_calise(problem, S, margin=margin, max_pole_magnitude=max_pole_magnitude,
                                              max_iterations=run_options.get("max_iterations", 2000))
                more = []
            runs.append(dict(start=i, plan=plan, options=run_options, G=G, iterations=its, notes=more, history=hist))
    # The runs are compared on the objective they minimise (J of the shifted loop for "shifted").
    shift = margin if formulation == "shifted" else 0.0
    costs = [float(ltr_cost(problem, run["G"], shift=shift, check=False))
             if bool(is_feasible(obj0, run["G"], margin, max_pole_magnitude)) else np.inf for run in runs]
    best = int(np.argmin(np.nan_to_num(costs, nan=np.inf)))
    G, history = runs[best]["G"], runs[best]["history"]
    iterations = sum(run["iterations"] for run in runs)
    if n_started < n_starts:
        notes.append(f"only {n_started - 1} of the {n_starts - 1} perturbed starts were found "
                     f"(4 x {n_starts} perturbations tried)")
    if len(runs) > 1:
        word = _word_of(formulation)

        def describe(run):
            if method != "barrier-newton":
                return method
            return ("with" if run["plan"] else "without") + f" rho continuation, mu0 {_barrier_options(run['options'])['mu0']:g} J0"

        if n_started == 1:
            notes.append(f"best of {len(runs)} runs from the same start: "
                         + "; ".join(f"{describe(r)}: {word} {c:.6g}" for r, c in zip(runs, costs))
                         + f"; kept run {best + 1}")
        else:
            lowest = [min(c for r, c in zip(runs, costs) if r["start"] == i) for i in range(n_started)]
            notes.append(f"best of {len(runs)} runs ({len(plans)} from each of {n_started} starts: the start and "
                         f"{n_started - 1} seeded log-normal perturbations of it, seed {start_seed}): lowest "
                         f"{word} per start " + ", ".join(f"{c:.6g}" for c in lowest)
                         + f"; kept start {runs[best]['start']} (0: the given start; {describe(runs[best])})")
        table = [dict(start=r["start"], cost=c, iterations=r["iterations"],
                      **(dict(rho_continuation=bool(r["plan"]), mu0=float(_barrier_options(r["options"])["mu0"]))
                         if method == "barrier-newton" else {}))
                 for r, c in zip(runs, costs)]
        history = dict(_history_dict(history), runs=table, best_run=best)
    notes.extend(runs[best]["notes"])
    if do_polish and np.isfinite(costs[best]):
        # The best end point of a run is often far from stationary (the barrier schedule ended with the inner
        # iterations cut at max_inner): a long run at the small barrier weights continues from it.
        polish_options = {**options, **POLISH_OPTIONS}
        Gp, its, more, _ = _run_barrier_newton(Objective(problem, jnp.asarray(G)), G, formulation, margin,
                                               max_pole_magnitude, polish_options, on_chunk)
        iterations += its
        cost_p = float(ltr_cost(problem, Gp, shift=shift, check=False))
        kept = bool(np.isfinite(cost_p) and cost_p <= costs[best])
        notes.append(f"polish ({its} iterations at mu0 {POLISH_OPTIONS['mu0']:g} J, {POLISH_OPTIONS['max_inner']} per "
                     f"stage): {_word_of(formulation)} {costs[best]:.6g} -> {cost_p:.6g}" + ("" if kept else ", not kept"))
        if kept:
            G = Gp
            notes.extend(more)
        history = dict(_history_dict(history),
                       polish=dict(cost_before=costs[best], cost_after=cost_p, iterations=its, kept=kept))
    if do_active_set and bool(is_feasible(obj0, G, margin, max_pole_magnitude)):
        G, its, more, record_phase = _active_set_phase(problem, G, margin, max_pole_magnitude)
        iterations += its
        notes.extend(more)
        history = dict(_history_dict(history), active_set=record_phase)
    if record_iterates:
        history["iterates"] = iterates
    return _finalise(problem, G, method=method, formulation=formulation, margin=margin,
                     max_pole_magnitude=max_pole_magnitude, iterations=iterations, t0=t0, tol=tol, notes=notes,
                     history=history)
