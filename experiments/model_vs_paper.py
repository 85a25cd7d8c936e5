"""Why the model does not reproduce the paper's printed mu, H'22s, H'21s (issue 2, section 4).

Compares `jflex.two_time_scale(params, 0.0)` (the documented De Luca-Siciliano
conventions) with the printed numbers of Section 4 (`jflex.paper`), then tests
alternative conventions and parameter readings. Each alternative is scored by

- e22, e21: RMS over the entries of log|model / printed| (0.005 is the size of
  3-significant-digit rounding; 0.69 means a typical factor of 2);
- sign: how many entries of H'22s and H'21s have the opposite sign;
- e_freq: RMS of log(model / printed) over the four fast open-loop frequencies
  sqrt(eig H'22s), against the values computed from the printed matrix
  (10.34, 13.64, 67.33, 85.33; the paper rounds them to 10.3, 13.6, 67.4, 85.3);
- mu: the model's mu = 1 / min k_ij with EI = 1 N m^2 (printed 0.0503).

Alternative conventions that the library does not offer are re-implemented here
(clearly named `variant_*`) on top of the library's own mode solver and
mass-matrix routine; the default variant is checked against the library first.

Run:  python experiments/model_vs_paper.py   (prints Markdown tables, ~1 min on one core)
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

import jflex
from jflex import paper
from jflex.model import ArmModel, ClampedModes, quadrature

P22 = np.asarray(paper.H22P)
P21 = np.asarray(paper.H21P)
PAPER_FAST = np.sqrt(np.sort(np.linalg.eigvals(P22).real))  # 10.34, 13.64, 67.33, 85.33


# ----------------------------------------------------------------------------- scoring
def fast_frequencies(H22p):
    return np.sqrt(np.sort(np.linalg.eigvals(np.asarray(H22p)).real))


def score(H22p, H21p, mu):
    H22p, H21p = np.asarray(H22p), np.asarray(H21p)
    e22 = float(np.sqrt(np.mean(np.log(np.abs(H22p / P22)) ** 2)))
    e21 = float(np.sqrt(np.mean(np.log(np.abs(H21p / P21)) ** 2)))
    signs = int(np.sum(np.sign(H22p) != np.sign(P22)) + np.sum(np.sign(H21p) != np.sign(P21)))
    freq = fast_frequencies(H22p)
    e_freq = float(np.sqrt(np.mean(np.log(freq / PAPER_FAST) ** 2)))
    return dict(e22=e22, e21=e21, signs=signs, e_freq=e_freq, freq=freq, mu=float(mu))


def fmt(x, digits=4):
    return f"{x:.{digits}g}"


def row(name, s, note=""):
    f = ", ".join(f"{v:.2f}" for v in s["freq"])
    return f"| {name} | {fmt(s['mu'])} | {f} | {s['e22']:.4f} | {s['e21']:.4f} | {s['signs']} | {s['e_freq']:.3f} | {note} |"


HEADER = (
    "| variant | mu (EI=1) | fast freqs (tau) | e22 | e21 | sign errors | e_freq | note |\n"
    "|---|---|---|---|---|---|---|---|"
)


# ----------------------------------------------------------------------------- variants
def variant_model(
    params: jflex.ArmParams,
    *,
    tip_loads=None,
    normalisation: str = "link_mass_with_tip",
    hub2_rotates_with: str = "link2_base",
    link_inertia_override=None,
):
    """An `ArmModel` built like the library's, with one convention changed.

    Arguments:
        params: the arm.
        tip_loads: (ML, JL) pairs replacing `params.tip_loads()` in the mode problem only.
        normalisation: "link_mass_with_tip" (library), "link_mass_no_tip"
            (integral rho phi^2 = m), "unit_with_tip" (tip terms included, = 1 kg),
            "unit_tip_deflection" (phi(l) = 1).
        hub2_rotates_with: "link2_base" (library: q1 + q2 + link-1 tip slope) or
            "link1_tip" (hub 2 inertia turns with q1 + link-1 tip slope only).
        link_inertia_override: (J1, J2) rigid link inertias about the joints used in
            place of m l^2 / 3 (the difference is added as a rotary inertia turning
            with the link's base angle).

    Returns:
        (ArmModel, extra_rotary (6, 6)) where extra_rotary is added to the mass matrix.
    """
    ML, JL = params.tip_loads() if tip_loads is None else tip_loads
    per_link = []
    for i in range(2):
        d = jflex.model.link_modes(
            params.link_lengths[i], params.link_masses[i], params.flexural_rigidities[i], ML[i], JL[i]
        )
        if normalisation != "link_mass_with_tip":
            x, wq = quadrature(params.link_lengths[i])
            rho = params.link_densities[i]
            b, c1, c2 = d["beta"], d["coefficients"][:, 0], d["coefficients"][:, 1]
            bx = b * x[:, None]
            phi = c1 * (jnp.sin(bx) - jnp.sinh(bx)) + c2 * (jnp.cos(bx) - jnp.cosh(bx))
            if normalisation == "link_mass_no_tip":
                s = jnp.sqrt(params.link_masses[i] / jnp.sum(wq[:, None] * rho * phi**2, axis=0))
            elif normalisation == "unit_with_tip":
                s = jnp.sqrt(1.0 / params.link_masses[i]) * jnp.ones(2)
            elif normalisation == "unit_tip_deflection":
                s = 1.0 / d["phi_e"]
            else:
                raise ValueError(f"unknown normalisation {normalisation!r}")
            d = dict(d)
            for key in ("phi_e", "dphi_e", "v", "w"):
                d[key] = d[key] * s
            d["coefficients"] = d["coefficients"] * s[:, None]
            d["stiffness"] = d["stiffness"] * s**2
        per_link.append(d)
    stacked = {k: jnp.stack([per_link[0][k], per_link[1][k]]) for k in per_link[0]}
    modes = ClampedModes(link_lengths=params.link_lengths, **stacked)
    nodes, weights, phis = [], [], []
    for i in range(2):
        x, wq = quadrature(params.link_lengths[i])
        nodes.append(x)
        weights.append(wq * params.link_densities[i])
        phis.append(modes.shape(i, x))
    extra = np.zeros((6, 6))
    a1 = np.array([1.0, 0, 0, 0, 0, 0])
    a2 = np.concatenate([[1.0, 1.0], np.asarray(modes.dphi_e[0]), [0, 0]])
    tip1 = np.concatenate([[1.0, 0.0], np.asarray(modes.dphi_e[0]), [0, 0]])
    if hub2_rotates_with == "link1_tip":
        Jh2 = float(params.hub_inertias[1])
        extra += Jh2 * (np.outer(tip1, tip1) - np.outer(a2, a2))
    elif hub2_rotates_with != "link2_base":
        raise ValueError(hub2_rotates_with)
    if link_inertia_override is not None:
        J = np.asarray(params.link_inertias)
        extra += (link_inertia_override[0] - J[0]) * np.outer(a1, a1)
        extra += (link_inertia_override[1] - J[1]) * np.outer(a2, a2)
    model = ArmModel(params, modes, jnp.stack(nodes), jnp.stack(weights), jnp.stack(phis))
    return model, extra


def variant_primed(model, extra, *, mu_from=None, postmultiply=False, q2=0.0):
    """H'22s, H'21s and mu of eq. (4-5) from a (variant) model.

    Arguments:
        mu_from: None (library: mu = 1 / min k) or (link, mode) of the stiffness defining mu.
        postmultiply: H22 K_tilde and H21 (unchanged) instead of K_tilde H22, K_tilde H21.
    """
    theta = jnp.zeros(6).at[1].set(q2)
    M = np.asarray(jflex.mass_matrix(model, theta)) + extra
    H = np.linalg.inv(M)
    k = np.asarray(model.modes.stiffness).reshape(-1)
    mu = 1.0 / (k.min() if mu_from is None else k[2 * mu_from[0] + mu_from[1]])
    Kt = np.diag(mu * k)
    H21, H22 = H[2:, :2], H[2:, 2:]
    if postmultiply:
        return H22 @ Kt, Kt @ H21, mu
    return Kt @ H22, Kt @ H21, mu


def library_primed(params):
    ts = jflex.two_time_scale(params, 0.0)
    return np.asarray(ts.H22p), np.asarray(ts.H21p), float(ts.mu)


# ----------------------------------------------------------------------------- analyses
def implied_k_tilde(H22p):
    """The positive diagonal K_tilde (K_tilde_11 = 1) making K_tilde^-1 H'22 symmetric.

    H'22 = K_tilde H22 with H22 symmetric requires K_i / K_j = H'_ij / H'_ji for all
    six pairs: three unknowns, six equations, solved in logs by least squares.

    Returns:
        (K_tilde diagonal (4,), residuals of the six log equations).
    """
    rows, rhs = [], []
    for i, j in itertools.combinations(range(4), 2):
        r = np.zeros(4)
        r[i], r[j] = 1.0, -1.0
        rows.append(r)
        rhs.append(np.log(H22p[i, j] / H22p[j, i]))
    rows.append(np.eye(4)[0])
    rhs.append(0.0)
    A, b = np.array(rows), np.array(rhs)
    a = np.linalg.lstsq(A, b, rcond=None)[0]
    return np.exp(a), (A @ a - b)[:6]


def mode_scaling_fit(H22p, H21p):
    """Best fit of the printed matrices by a rescaling of the model's modes.

    Rescaling the modes d -> S d (S diagonal) and the choice of the stiffness that
    defines mu change the primed matrices to c S H'22 S^-1 and c S H'21. Fit
    log c and log s_i (5 unknowns) to the 24 log-magnitudes by linear least squares.

    Returns:
        (c, s (4,), e22, e21 after the fit).
    """
    rows, rhs = [], []
    for i in range(4):
        for j in range(4):
            r = np.zeros(5)
            r[0] += 1.0
            r[1 + i] += 1.0
            r[1 + j] -= 1.0
            rows.append(r)
            rhs.append(np.log(abs(P22[i, j] / H22p[i, j])))
        for k in range(2):
            r = np.zeros(5)
            r[0] = 1.0
            r[1 + i] = 1.0
            rows.append(r)
            rhs.append(np.log(abs(P21[i, k] / H21p[i, k])))
    A, b = np.array(rows), np.array(rhs)
    x = np.linalg.lstsq(A, b, rcond=None)[0]
    res = A @ x - b
    is22 = np.arange(24) % 6 < 4  # rows were appended per i: four H'22 entries, then two H'21
    e22 = float(np.sqrt(np.mean(res[is22] ** 2)))
    e21 = float(np.sqrt(np.mean(res[~is22] ** 2)))
    return np.exp(x[0]), np.exp(x[1:]), e22, e21


def reconstructed_mass_matrix(M11s):
    """The 6x6 M(q2=0, d=0) implied by the printed H'22s, H'21s and a rigid-arm M11s.

    With H22 = K_tilde^-1 H'22 (K_tilde from `implied_k_tilde`, symmetrised),
    H21 = K_tilde^-1 H'21, and eq. (9) H11 = M11s^-1 + H12 H22^-1 H21, M = H^-1.
    Note M21 = -(H'22^-1 H'21) M11s does not depend on K_tilde at all.
    """
    Kt, _ = implied_k_tilde(P22)
    H22 = np.diag(1 / Kt) @ P22
    H22 = 0.5 * (H22 + H22.T)
    H21 = np.diag(1 / Kt) @ P21
    H11 = np.linalg.inv(M11s) + H21.T @ np.linalg.solve(H22, H21)
    return np.linalg.inv(np.block([[H11, H21.T], [H21, H22]]))


def matrix_md(A, rows_, cols_):
    out = "| | " + " | ".join(cols_) + " |\n|---|" + "---|" * len(cols_) + "\n"
    for name, r in zip(rows_, A):
        out += f"| {name} | " + " | ".join(f"{v:.4g}" for v in r) + " |\n"
    return out


def main():
    base = jflex.ArmParams()
    labels = ["d11", "d12", "d21", "d22"]

    # 0. The variant machinery with no change reproduces the library.
    A0, B0, mu0 = library_primed(base)
    A1, B1, mu1 = variant_primed(*variant_model(base))
    check = max(np.max(np.abs(A1 - A0) / np.abs(A0)), np.max(np.abs(B1 - B0) / np.abs(B0)), abs(mu1 / mu0 - 1))
    print(f"<!-- variant machinery vs library, max relative difference: {check:.1e} -->\n")

    # 1. Model versus paper.
    modes = jflex.clamped_modes(base)
    print("## 1. Model (documented conventions, stated data) versus the paper\n")
    print("| quantity | model | paper |\n|---|---|---|")
    print(f"| clamped frequencies, Hz (link 1; link 2) | {np.asarray(modes.frequencies_hz[0]).round(4)}; {np.asarray(modes.frequencies_hz[1]).round(4)} | - |")
    print(f"| mu | {mu0:.4f} | {paper.MU} |")
    print(f"| K_tilde diagonal | {np.diag(np.asarray(jflex.two_time_scale(base, 0.0).K_tilde)).round(2)} | {implied_k_tilde(P22)[0].round(2)} (implied, see 2) |")
    print(f"| fast open-loop frequencies (tau) | {fast_frequencies(A0).round(2)} | {PAPER_FAST.round(2)} (printed {paper.OPEN_LOOP_FREQUENCIES}) |")
    print(f"| diag H'22s (invariant under mode scaling up to one factor) | {np.diag(A0).round(1)} | {np.diag(P22)} |")
    print("\nH'22s, model / paper (entrywise ratio):\n")
    print(matrix_md(A0 / P22, labels, labels))
    print("H'21s, model / paper (entrywise ratio):\n")
    print(matrix_md(B0 / P21, labels, ["u1", "u2"]))

    # 2. What the printed matrices imply on their own.
    Kt, res = implied_k_tilde(P22)
    H22 = np.diag(1 / Kt) @ P22
    print("## 2. What the printed matrices imply\n")
    print(f"- K_tilde making K_tilde^-1 H'22s symmetric: {Kt.round(3)}; log residuals of the six pair equations "
          f"{np.abs(res).max():.1e} (3-digit rounding: ~5e-3). So the printed H'22s IS K_tilde H22 for a symmetric H22.")
    print(f"- eigenvalues of the symmetrised H22 = K_tilde^-1 H'22s: {np.linalg.eigvalsh(0.5 * (H22 + H22.T)).round(3)} (positive definite).")
    G_p = np.linalg.solve(P22, P21)
    G_m = np.linalg.solve(A0, B0)
    M_model = np.asarray(jflex.mass_matrix(base, jnp.zeros(6)))
    M11s = M_model[:2, :2]
    print("- G = H'22s^-1 H'21s = H22^-1 H21 = -M21 M11s^-1 does not depend on K_tilde or mu. Printed / model:\n")
    print(matrix_md(G_p / G_m, labels, ["u1", "u2"]))
    Mrec = reconstructed_mass_matrix(M11s)
    names6 = ["q1", "q2"] + labels
    print("- M(q2 = 0, d = 0) reconstructed from the printed matrices with the model's rigid M11s:\n")
    print(matrix_md(Mrec, names6, names6))
    print("  and the model's:\n")
    print(matrix_md(M_model, names6, names6))
    X2 = -np.linalg.solve(G_p[2:], M_model[4:, :2])
    X1 = -np.linalg.solve(G_p[:2], M_model[2:4, :2])
    print("- The rigid-arm M11s for which the printed G reproduces the model's link-2 coupling rows "
          f"M21[d2j, :] exactly: {X2.round(4).tolist()} (nearly symmetric: 2 x 2 solve, no symmetry imposed); "
          f"model M11s {M11s.round(4).tolist()}. Only the q1-q1 entry differs, by {X2[0, 0] - M11s[0, 0]:.3f} kg m^2 "
          f"= (1.0 - 0.2 kg) x l1^2 if the hub mass at joint 2 is 1 kg. (The same solve with the link-1 rows gives "
          f"{X1.round(3).tolist()}, not symmetric: link 1's modes differ too.)\n")

    # 3. Alternatives at the stated data.
    print("## 3. Alternative conventions and parameter readings\n")
    print(HEADER)
    print(row("library default (stated data, hub2 mass 0.2)", score(A0, B0, mu0)))
    ML, JL = base.tip_loads()
    l2, m2 = float(base.link_lengths[1]), float(base.link_masses[1])
    alts = {
        "normalisation: integral rho phi^2 = m (no tip terms)": dict(normalisation="link_mass_no_tip"),
        "normalisation: to 1 kg (tip terms included)": dict(normalisation="unit_with_tip"),
        "normalisation: unit tip deflection": dict(normalisation="unit_tip_deflection"),
        "hub 2 inertia turns with link 1's tip (q1 + slope)": dict(hub2_rotates_with="link1_tip"),
        "link-1 tip inertia without J_h2": dict(tip_loads=(ML, jnp.stack([JL[0] - base.hub_inertias[1], JL[1]]))),
        "link-1 tip inertia without J_p": dict(tip_loads=(ML, jnp.stack([JL[0] - base.payload_inertia, JL[1]]))),
        "link-1 tip inertia = J_h2 only": dict(tip_loads=(ML, jnp.stack([base.hub_inertias[1], JL[1]]))),
        "link-1 tip loads: no rotary inertia": dict(tip_loads=(ML, jnp.stack([0.0 * JL[0], JL[1]]))),
        "link-1 tip mass = m_h2 only (link 2 as external)": dict(tip_loads=(jnp.stack([base.hub2_mass, ML[1]]), JL)),
        "link-2 tip loads without J_p": dict(tip_loads=(ML, jnp.stack([JL[0], 0.0 * JL[1]]))),
        "link inertias 0.066 (not m l^2/3)": dict(link_inertia_override=(paper.LINK_INERTIA, paper.LINK_INERTIA)),
    }
    for name, kw in alts.items():
        model, extra = variant_model(base, **kw)
        print(row(name, score(*variant_primed(model, extra))))
    for lm, name in [((0, 1), "mu from k12"), ((1, 0), "mu from k21"), ((1, 1), "mu from k22")]:
        print(row(name, score(*variant_primed(*variant_model(base), mu_from=lm))))
    print(row("post-multiplied: H22 K_tilde", score(*variant_primed(*variant_model(base), postmultiply=True))))
    # Mode sign flips: similarity by diag(+-1), best pattern.
    best = None
    for sg in itertools.product([1, -1], repeat=3):
        S = np.diag((1,) + sg)
        s = score(S @ A0 @ S, S @ B0, mu0)
        if best is None or s["signs"] < best[1]["signs"]:
            best = (sg, s)
    print(row(f"mode sign flips: fewest sign errors with pattern {best[0]} (d12, d21, d22) = the library's", best[1]))
    c, sfit, e22f, e21f = mode_scaling_fit(A0, B0)
    print(f"| best rescaling of the modes + mu factor (c = {c:.3f}, s = {sfit.round(3)}) | - | - | {e22f:.3f} | {e21f:.3f} | - | - | least squares, 5 dof |")
    for name, kw, note in [
        ("link masses 1 kg", dict(link_masses=(1.0, 1.0)), ""),
        ("payload 0.2 kg", dict(payload_mass=0.2), ""),
        ("EI2 = 2 EI1", dict(flexural_rigidities=(1.0, 2.0)), "K_tilde ratios change"),
        ("hub inertia J_h1 = 0.9 (adds 0.8 to M11s_11 only)", dict(hub_inertias=(0.9, 0.1)), "rigid-only fix: fails"),
        ("hub mass at joint 2 = 1.0 kg", dict(hub2_mass=1.0), "**explains the matrices**"),
    ]:
        p = base.replace(**kw)
        print(row(name, score(*library_primed(p)), note))
    print()

    # 4. Scan and fit of the hub mass, then a free fit of the masses and inertias.
    print("## 4. Hub mass at joint 2: scan and free fits\n")
    print("| m_h2, kg | e22 | e21 | sign errors | fast freqs | mu (EI=1) |\n|---|---|---|---|---|---|")
    for mh in [0.2, 0.5, 0.8, 0.9, 0.95, 1.0, 1.05, 1.1, 1.2, 1.5]:
        s = score(*library_primed(base.replace(hub2_mass=mh)))
        print(f"| {mh} | {s['e22']:.4f} | {s['e21']:.4f} | {s['signs']} | {', '.join(f'{v:.2f}' for v in s['freq'])} | {s['mu']:.4f} |")
    # Below m_h2 ~ 0.7 the entry H'21s[d21, u2] has the opposite sign, so the fits start beyond the crossing.
    # The fits are jflex.identify's (Levenberg-Marquardt through the model) on the 24 printed
    # entries, residuals in units of half a unit of each entry's last printed digit; scored here
    # by the RMS log residual of the table above.
    primed = jflex.paper_targets(("H22p", "H21p"))

    def rms_log(p):
        A, B, _ = library_primed(p)
        return float(np.sqrt(np.mean(np.concatenate([np.log(np.abs(A / P22)).ravel(), np.log(np.abs(B / P21)).ravel()]) ** 2)))

    start = base.replace(hub2_mass=0.8)
    res1 = jflex.identify(start, primed, free=("hub2_mass",))
    print(f"\n- one-parameter fit (`jflex.identify`, from 0.8 kg): m_h2 = {float(res1.params.hub2_mass):.4f} "
          f"+- {float(res1.standard_errors['hub2_mass']):.4f} kg, RMS log residual over the 24 entries "
          f"{rms_log(res1.params):.4f}, worst entry {np.abs(res1.residuals).max():.1f} half-units (converged: {res1.converged})")
    free7 = ("link_masses", "hub2_mass", "payload_mass", "hub_inertias", "payload_inertia")
    res7 = jflex.identify(start, primed, free=free7)
    q = res7.params
    fit7 = {"m1": q.link_masses[0], "m2": q.link_masses[1], "mh2": q.hub2_mass, "mp": q.payload_mass,
            "Jh1": q.hub_inertias[0], "Jh2": q.hub_inertias[1], "Jp": q.payload_inertia}
    print("- seven-parameter fit (`jflex.identify`, masses and inertias, from the stated values with m_h2 = 0.8): "
          + ", ".join(f"{k} = {float(v):.4g}" for k, v in fit7.items())
          + f"; RMS log residual {rms_log(q):.4f}; chi2 {res7.chi2:.3g} on {res7.dof} degrees of freedom; "
          f"worst entry {res7.residual_labels[int(np.argmax(np.abs(res7.residuals)))]} at "
          f"{np.abs(res7.residuals).max():.2f} half-units (converged: {res7.converged})")
    print(f"  (singular values of the scaled Jacobian: {np.round(res7.singular_values, 2)}; relative standard "
          f"errors {', '.join(f'{k} {np.round(v, 4)}' for k, v in res7.relative_standard_errors.items())}; "
          "with EI and mu as well, see experiments/identification.py and docs/identification.md)")
    best_p = base.replace(hub2_mass=1.0)
    dJ = paper.LINK_INERTIA - float(best_p.link_inertias[0])
    equiv = best_p.replace(hub_inertias=(paper.HUB_INERTIA + dJ, paper.HUB_INERTIA + dJ))
    A, B, mu = library_primed(best_p)
    s = score(A, B, mu)
    print(f"\n## 5. The arm with m_h2 = 1 kg\n")
    print(f"- fast open-loop frequencies {s['freq'].round(2)} (printed 10.3, 13.6, 67.4, 85.3; from the printed matrix {PAPER_FAST.round(2)})")
    print(f"- K_tilde {np.diag(np.asarray(jflex.two_time_scale(best_p, 0.0).K_tilde)).round(3)} (implied by the printed H'22s: {Kt.round(3)})")
    Ae, Be, mue = library_primed(equiv)
    print(f"- largest entry deviation, m_h2 = 1 kg: {np.abs(np.log(np.abs(np.concatenate([(A / P22).ravel(), (B / P21).ravel()])))).max():.4f}; "
          f"with the 0.066 link inertias: {np.abs(np.log(np.abs(np.concatenate([(Ae / P22).ravel(), (Be / P21).ravel()])))).max():.4f} (3-digit rounding of a printed entry a.bc allows up to 0.005/a.bc, i.e. 0.0005 to 0.005)")
    P = np.concatenate([P22.ravel(), P21.ravel()])
    half_ulp = 0.5 * 10.0 ** (np.floor(np.log10(np.abs(P))) - 2)
    for label, (X, Y) in [("m_h2 = 1 kg", (A, B)), ("m_h2 = 1 kg, 0.066 link inertias", (Ae, Be))]:
        dev = np.abs(np.concatenate([X.ravel(), Y.ravel()]) - P) / half_ulp
        print(f"- {label}: entries within the printed rounding bound (half a unit of the last printed digit): "
              f"{int(np.sum(dev <= 1))} of 24, within 3 bounds: {int(np.sum(dev <= 3))}; worst {dev.max():.1f} x the bound")
    print(f"- mu = {mu:.4f} with EI = 1 N m^2; mu = 0.0503 needs EI = {mu / paper.MU:.2f} N m^2 (both links)")
    print("\nH'22s (model, m_h2 = 1 kg) / printed:\n")
    print(matrix_md(A / P22, labels, labels))
    print("H'21s (model, m_h2 = 1 kg) / printed:\n")
    print(matrix_md(B / P21, labels, ["u1", "u2"]))
    print("Refinement: the seven-parameter fit lowers J_h1 and J_h2 by ~7e-4, i.e. the paper used the printed")
    print("link inertia 0.066 instead of m l^2/3 = 0.0667:\n")
    print(HEADER)
    print(row("m_h2 = 1 kg", s))
    mod, ex = variant_model(best_p, link_inertia_override=(paper.LINK_INERTIA, paper.LINK_INERTIA))
    print(row("m_h2 = 1 kg, link inertias 0.066 in M", score(*variant_primed(mod, ex))))
    ML1, JL1 = best_p.tip_loads()
    JL1 = jnp.stack([JL1[0] - best_p.link_inertias[1] + paper.LINK_INERTIA, JL1[1]])
    mod, ex = variant_model(best_p, tip_loads=(ML1, JL1), link_inertia_override=(paper.LINK_INERTIA, paper.LINK_INERTIA))
    print(row("m_h2 = 1 kg, link inertias 0.066 in M and in link 1's tip inertia", score(*variant_primed(mod, ex))))
    # The same arm with no re-implementation: a rigid inertia change of a link about its
    # joint enters M and J_L1 exactly like the same change of the hub inertia at that joint.
    print(row(f"library: m_h2 = 1 kg, hub inertias 0.1 + ({dJ:.2e}) (equivalent)", score(*library_primed(equiv))))
    print()
    m1 = jflex.clamped_modes(best_p)
    k = np.asarray(m1.stiffness)
    print("Candidate definitions of mu for this arm (EI = 1 N m^2), printed 0.0503:\n")
    print("| definition | mu |\n|---|---|")
    print(f"| 1/k11, modes normalised to the link mass (library) | {1 / k[0, 0]:.4f} |")
    print(f"| 1/k11, modes normalised to 1 kg | {0.2 / k[0, 0]:.4f} |")
    print(f"| 1/k11, unit tip deflection | {float(m1.phi_e[0, 0]) ** 2 / k[0, 0]:.4f} |")
    print(f"| 1/omega11^2 | {1 / float(m1.omega[0, 0]) ** 2:.4f} |")
    print(f"| 1/k21 (normalised to 1 kg) | {0.2 / k[1, 0]:.4f} |")
    print(f"| 1/k12 (normalised to 1 kg) | {0.2 / k[0, 1]:.4f} |")
    mod0, ex0 = variant_model(best_p, normalisation="link_mass_no_tip")
    k_nt = np.asarray(mod0.modes.stiffness)
    print(f"| 1/k11, normalised without tip terms | {1 / k_nt[0, 0]:.4f} |")
    phys = np.sort(np.linalg.eigvals(A / mu).real)
    print(f"| 1/(lowest physical fast eigenvalue of K H22) | {1 / phys[0]:.4f} |")


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    main()
