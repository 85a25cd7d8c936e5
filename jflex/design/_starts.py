"""Starting points: a stabilising gain by shift continuation, and seeded perturbations of a start.

The barrier methods need a start inside the constraints: `stabilising_start` moves G = 0 (abscissa 0:
the plant modes are undamped and P0 is nilpotent) to a gain with spectral abscissa below a target;
`perturbed_starts` makes the other starting points of `jflex.design.MultiStart`.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ..linalg import spectral_abscissa
from ._barrier_newton import barrier_newton_host, _eigvals, _factor_below, mu_free_model, sum_models
from ._ltr import LTRProblem, _check_gain, closed_loop
from ._ltr_derivatives import eigen_term_derivatives, kron_derivatives, term_values



def stabilising_start(
    problem: LTRProblem | Sequence[LTRProblem],
    G0: Float[ArrayLike, "p q"] | None = None,
    *,
    target_abscissa: float = -0.05,
    max_stages: int = 60,
    inner: int = 25,
    max_pole_magnitude: float | None = None,
) -> tuple[Float[Array, "p q"], bool]:
    """A gain whose closed loop has spectral abscissa below ``target_abscissa`` (and, if given, every pole
    inside ``max_pole_magnitude``).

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
        max_pole_magnitude: optional bound r on every closed-loop |lambda|, kept at every step (the stage
            function adds the pole-magnitude barrier, `jflex.PoleBound`'s, and is infinite outside it): for
            moving a gain that already meets the bound back inside the margin without leaving the bound
            (G0 must then meet it; ``success`` also requires it).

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

    r = None if max_pole_magnitude is None else jnp.asarray(float(max_pole_magnitude))
    G, ok = shift_continuation(abscissa, lambda G, c: barrier_newton_host(
        _stabilise_model, (problems, c, r), G, jnp.asarray(0.0), shift_stage_options(inner)).G,
        G, target_abscissa, max_stages)
    if r is not None:
        ok = ok and all(float(jnp.max(jnp.abs(_eigvals(closed_loop(p, G))))) < float(r) for p in problems)
    return G, ok


def shift_continuation(abscissa, stage, x, target: float, max_stages: int):
    """The shift continuation of `stabilising_start`, for any parametrisation x of the gain (G itself, or the
    free parameters theta of an `jflex.design.H2Problem`).

    While alpha(x) >= target (at most ``max_stages`` times): c = alpha + max(0.1 |alpha|, 0.05), and
    x = stage(x, c), a few trust-region Newton steps on the log trace barrier at shift c (finite iff alpha < c).

    Arguments:
        abscissa: x -> alpha (a float; the largest over several plants).
        stage: (x, c) -> x.
        x: the start.
        target: the abscissa to get below.
        max_stages: the number of shift updates at most.

    Returns:
        (x, success).
    """
    for _ in range(max_stages):
        alpha = abscissa(x)
        if alpha < target:
            return x, True
        x = stage(x, jnp.asarray(alpha + max(0.1 * abs(alpha), 0.05)))
    return x, abscissa(x) < target


def shift_stage_options(inner: int) -> tuple:
    """The `BarrierNewton` options of one shift stage: ``inner`` steps at one weight (the barrier is the
    whole objective: mu unused)."""
    return (("inner_tol", 1e-10), ("max_inner", inner), ("max_iterations", inner), ("max_stages", 1),
            ("mu_factor", 1.0), ("mu_final", 0.0))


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


def _stabilise_model(problems, c, r=None):
    """model of sum_i log trace X_c,i, (A_c,i(G) - c I) X + X (.)^T + I = 0: finite iff every alpha_i < c (mu unused);
    with a pole bound r, plus the pole-magnitude barrier (`jflex.PoleBound`), finite iff also every |lambda| < r."""
    # (the pole bound's term is `jflex.PoleBound.barrier_term`, written out: r is traced here)
    terms = (("log_trace", -c),) if r is None else (("log_trace", -c), ("cayley_log_trace", r))

    def one(problem, G, _mu):
        factor, ok = _factor_below(problem, G, c)
        if r is not None:
            ok = ok & (jnp.max(jnp.abs(factor.lam)) < r)
        parts, accurate = eigen_term_derivatives(problem, G, terms, factor, term_values(problem, G, terms, factor))
        b, g, H = (sum(x[i] for x in parts) for i in range(3))
        # At an infeasible trial point the derivatives are never used (its value is inf: rejected), and the
        # eigen-basis result is taken as it is (no Kronecker fallback there).
        return jnp.where(ok & jnp.isfinite(b), b, jnp.inf), g, H, accurate | ~ok

    def exact(problem, G):  # the Kronecker fallback, at a feasible G
        b, g, H = (sum(x[i] for x in kron_derivatives(problem, G, terms)) for i in range(3))
        return jnp.where(jnp.isfinite(b), b, jnp.inf), g, H

    return sum_models([mu_free_model(functools.partial(one, p), functools.partial(exact, p)) for p in problems])



