"""Is the bounded (2, 2) design near a KKT point? An active-set check (README, fixed-order compensator).

The default `design_compensator` for the paper problem (2, 2) with every
closed-loop pole within |lambda| <= 1000 ends with both constraints active:
the rightmost eigenvalue (real) on the margin alpha = -0.01 and the fastest
pair on the bound. This script starts there and runs a trust-region Newton
method on the face where both hold with equality,

    minimise J(G)  subject to  Re lambda_m(G) = -margin,  |lambda_f(G)| = bound,

with the exact Hessian of the Lagrangian: J's closed form
(`jflex._ltr_derivatives.cost_derivatives`) plus nu_i times the second
derivatives of the two eigenvalues (simple eigenvalues: first-order and
second-order perturbation theory in the closed loop's eigen basis, checked
here against finite differences). The multipliers are the least-squares ones,
the step is the exact trust-region step (`jflex._optimise._trust_region_step`)
in the face's tangent space, in coordinates relative to G, and each trial
point is projected back onto the face by Newton steps on the two constraints
(to 1e-10 inside both). A step is kept if J falls by at least a tenth of the
predicted decrease.

Where J settles, the KKT residual (`jflex.kkt_residual`) falls. Prints J, the
residual, the multipliers and the extreme eigenvalues of the reduced Hessian
every ``--every`` iterations; with ``--out DIR`` it writes
DIR/active_set_check.csv. Measured (README): J falls steadily for about 3000
steps (18.12559 to 18.11123) and settles from about 3250 on, at J 18.11120426
with KKT residual 2.5e-8, both multipliers positive: a KKT point of the bounded
problem (0.15 s per step; 400 steps, the old default, stop in the descent).

    python experiments/active_set_check.py [--iterations 4000] [--every 250] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import jflex
from jflex._design_report import BOUNDED_POLE_MAGNITUDE, CANONICAL
from jflex._ltr_derivatives import cost_derivatives
from jflex._optimise import _trust_region_step
from jflex._report import write_csv

jax.config.update("jax_enable_x64", True)


class Face:
    """The two active spectral constraints of the bounded problem, with their first and second derivatives."""

    def __init__(self, problem, margin, bound):
        self.A, self.B, self.C = (np.asarray(x) for x in (problem.A_aug, problem.B_aug, problem.C_aug))
        self.margin, self.bound = margin, bound

    def eigen(self, G):
        lam, W = np.linalg.eig(self.A - self.B @ G @ self.C)
        # beta = W^-1 B~, gamma = C~ W: d lambda_k along dG = E is -(beta E gamma)_kk.
        return lam, np.linalg.solve(W, self.B), self.C @ W

    def eigenvalue_derivatives(self, lam, beta, gamma, k, second=True):
        """(d lambda_k / dG (p, q), d2 lambda_k / dG2 (p q, p q) or None), complex, for a simple lambda_k."""
        gradient = -np.outer(beta[k], gamma[:, k])
        if not second:
            return gradient, None
        w = np.zeros(lam.size, complex)
        others = np.arange(lam.size) != k
        w[others] = 1.0 / (lam[k] - lam[others])
        X = (beta[k][None, :, None] * gamma.T[:, None, :]).reshape(lam.size, -1)  # X_j[ab] = beta_ka gamma_bj
        Y = (beta[:, :, None] * gamma[:, k][None, None, :]).reshape(lam.size, -1)  # Y_j[cd] = beta_jc gamma_dk
        H = X.T @ (w[:, None] * Y)
        return gradient, H + H.T

    def constraints(self, G, second=True):
        """[(c, grad c (flat), Hessian of c or None)] of c_m = Re lambda_m + margin and c_f = (|lambda_f| - bound) / bound."""
        lam, beta, gamma = self.eigen(G)
        km = int(np.argmax(lam.real + 1e-12 * lam.imag))
        kf = int(np.argmax(np.abs(lam) + 1e-12 * lam.imag))
        out = []
        g, H = self.eigenvalue_derivatives(lam, beta, gamma, km, second)
        out.append((lam[km].real + self.margin, g.real.ravel(), None if H is None else H.real))
        g, H = self.eigenvalue_derivatives(lam, beta, gamma, kf, second)
        g, r = g.ravel(), abs(lam[kf])
        d1 = (np.conj(lam[kf]) * g).real / r
        d2 = None if H is None else (
            (np.outer(np.conj(g), g).real + (np.conj(lam[kf]) * H).real) / r - np.outer(d1, d1) / r) / self.bound
        out.append(((r - self.bound) / self.bound, d1 / self.bound, d2))
        return out

    def values(self, G):
        lam = np.linalg.eigvals(self.A - self.B @ G @ self.C)
        return np.array([lam.real.max() + self.margin, (np.abs(lam).max() - self.bound) / self.bound])

    def project(self, G, target=(-1e-10, -1e-10), steps=6):
        """Newton steps (least-norm, relative coordinates) onto c = target."""
        target = np.asarray(target)
        for _ in range(steps):
            cons = self.constraints(G, second=False)
            c = np.array([ci for ci, _, _ in cons])
            if np.all(np.abs(c - target) < 1e-12):
                break
            Ac = np.stack([G.ravel() * gi for _, gi, _ in cons], axis=1)
            G = G * (1 + (-Ac @ np.linalg.solve(Ac.T @ Ac, c - target)).reshape(G.shape))
        return G


def check_derivatives(face, G, seed=0, step=1e-5):
    """Largest relative errors (first, second) of the directional derivatives against central differences.

    The relative step 1e-5 keeps the second difference (about 1e-8 here) well above the
    eigenvalues' rounding (eps |A_c|, about 1e-10 at |G| ~ 1e6).
    """
    E = np.random.default_rng(seed).standard_normal(G.shape) * np.abs(G) * step
    plus, centre, minus = (face.values(G + s * E) for s in (1, 0, -1))
    first, second = [], []
    for (_, g, H), cp, c0, cm in zip(face.constraints(G), plus, centre, minus):
        d1, d2 = g @ E.ravel(), E.ravel() @ H @ E.ravel()
        first.append(abs(d1 - (cp - cm) / 2) / abs(d1))
        second.append(abs(d2 - (cp - 2 * c0 + cm)) / abs(d2))
    return max(first), max(second)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=4000)
    ap.add_argument("--every", type=int, default=250)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    system = jflex.paper_fast_subsystem()
    lqr = jflex.full_state_design(system)
    problem = jflex.ltr_problem(system.A, system.B, system.C, lqr.K, (2, 2), CANONICAL["rho"])
    margin, bound = CANONICAL["margin"], BOUNDED_POLE_MAGNITUDE
    t0 = time.perf_counter()
    design = jflex.design_compensator(problem, margin=margin, max_pole_magnitude=bound)
    print(f"design_compensator: J {design.cost:.8g}, KKT {design.grad_norm:.2e}, active {list(design.multipliers)}, "
          f"{time.perf_counter() - t0:.1f} s")
    face = Face(problem, margin, bound)
    G = np.asarray(design.G)
    first, second = check_derivatives(face, G)
    print(f"eigenvalue derivatives against central differences: largest relative error {first:.1e} (first), "
          f"{second:.1e} (second)")
    G_end, G = G, face.project(G)
    J_end = float(jflex.ltr_cost(problem, jnp.asarray(G_end), check=False))
    c_end, c_face = face.values(G_end), face.values(G)
    print(f"projection onto the face: constraints {c_end[0]:.3g} (margin, 1/tau), "
          f"{c_end[1]:.3g} (bound, relative) -> {c_face[0]:.3g}, {c_face[1]:.3g}; "
          f"max relative change of G {np.max(np.abs(G / G_end - 1)):.2e}; J {J_end:.10g} -> "
          f"{float(jflex.ltr_cost(problem, jnp.asarray(G), check=False)):.10g}")
    radius, rows = 0.01, []
    for it in range(args.iterations + 1):
        J, g, H = (np.asarray(x) for x in cost_derivatives(problem, jnp.asarray(G)))
        s = G.ravel()
        gx, Hx = s * g.ravel(), s[:, None] * H * s[None, :]
        cons = face.constraints(G)
        Ac = np.stack([s * gi for _, gi, _ in cons], axis=1)
        nu = np.linalg.lstsq(Ac, -gx, rcond=None)[0]
        HL = Hx + sum(n * s[:, None] * Hc * s[None, :] for n, (_, _, Hc) in zip(nu, cons))
        Z = np.linalg.qr(Ac, mode="complete")[0][:, Ac.shape[1]:]
        gr, Hr = Z.T @ (gx + Ac @ nu), Z.T @ HL @ Z
        if it == 0:
            print(f"norm of the Hessian of J in relative coordinates: {np.linalg.norm(Hx, 2):.3g}")
        if it % args.every == 0:
            kkt = jflex.kkt_residual(problem, jnp.asarray(G), margin=margin, max_pole_magnitude=bound)
            ev = np.linalg.eigvalsh(Hr)
            rows.append(dict(iteration=it, J=float(J), kkt=kkt["kkt"], nu_margin=nu[0], nu_bound=nu[1],
                             reduced_hessian_min=ev[0], reduced_hessian_max=ev[-1], max_abs_G=float(np.abs(G).max()),
                             seconds=time.perf_counter() - t0))
            print(f"{it:4d}  J {J:.10g}  KKT {kkt['kkt']:.2e}  nu {nu[0]:+.4f} {nu[1]:.4f}  reduced Hessian "
                  f"{ev[0]:+.2e} .. {ev[-1]:.2e}  max|G| {np.abs(G).max():.4e}", flush=True)
        if it == args.iterations:
            break
        y = np.asarray(_trust_region_step(jnp.asarray(gr), jnp.asarray(Hr), radius))
        predicted = -(gr @ y + 0.5 * y @ Hr @ y)
        trial = face.project(G * (1 + (Z @ y).reshape(G.shape)))
        feasible = bool(np.all(face.values(trial) <= 0))
        J_trial = float(jflex.ltr_cost(problem, jnp.asarray(trial), check=False)) if feasible else np.inf
        ratio = (J - J_trial) / predicted if predicted > 0 else -1.0
        if ratio > 0.1:
            G = trial
            if ratio > 0.75 and np.linalg.norm(y) > 0.8 * radius:
                radius *= 2
        else:
            radius *= 0.25
    if args.out:
        os.makedirs(args.out, exist_ok=True)
        path = os.path.join(args.out, "active_set_check.csv")
        write_csv(path, rows)
        print("wrote", path)


if __name__ == "__main__":
    main()
