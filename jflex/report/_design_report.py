"""The ``paper_fast_design`` report section and Fig. 2a/2b (paper Section 4).

`paper_fast_design_section` runs the whole fast design on the paper's printed
matrices: the full-state LQR of eq. (15), then the fixed-order LTR compensator
(rho = 1e-6, p = 4, margin 0.01) for obs_indices (1, 3) and (2, 2), and returns
a JSON-ready dict with every quantity beside the number the paper prints.
`write_fig2` draws the singular values of the return difference (Fig. 2a) and
their minimum (Fig. 2b).
"""

from __future__ import annotations

import os
import time

import numpy as np

from ..design import (
    result_name,
    DEFAULT_STARTS,
    CompensatorStructure,
    closed_loop_plant_modes,
    design_compensator,
    full_state_design,
    ltr_problem,
    margins_from_sigma,
    min_sigma_over_frequency,
    moerder_calise,
    return_difference_sigma,
    stabilising_start,
)
from ..design.solvers import moerder_calise_fixed_point_test
from ..model import paper as _paper
from ..model import paper_fast_subsystem
from ._io import save_figure

#: The canonical problem of issue 5 (margin 0.01 in the fast time scale, rho = 1e-6).
CANONICAL = dict(rho=_paper.COMPENSATOR_RHO, margin=0.01)
#: Bandwidth bound of the second (bounded) formulation, rad per unit tau: about
#: the Nyquist frequency of the paper's 1 ms control period in the fast time
#: scale, pi sqrt(mu) / 1 ms = 705, rounded up.
BOUNDED_POLE_MAGNITUDE = 1000.0


def _tolist(x):
    return np.asarray(x, dtype=float).tolist()


def _paper_compensator():
    lo, hi = _paper.COMPENSATOR_GAIN_MARGIN_DB
    return dict(
        damping=_tolist(_paper.COMPENSATOR_DAMPING),
        sigma_min=_paper.COMPENSATOR_SIGMA_MIN,
        sigma_min_frequency=_paper.COMPENSATOR_SIGMA_MIN_FREQUENCY,
        gain_margin_db=[lo, hi],
        phase_margin_deg=_paper.COMPENSATOR_PHASE_MARGIN_DEG,
        N=_tolist(_paper.N_PRINTED),
        P_w=_tolist(_paper.P_W_PRINTED),
        note="printed N, P_w do not stabilise the loop of eq. (20) (NOTES.md)",
    )


def compensator_entry(system, design, structure, *, mc=None) -> dict:
    """One ``compensators`` entry of the section from a `jflex.Design`."""
    N, P_w = np.asarray(design.N), np.asarray(design.P_w)
    entry = dict(
        obs_indices=list(structure.obs_indices),
        rho=design.rho,
        formulation=design.formulation,
        margin=design.margin,
        max_pole_magnitude=design.max_pole_magnitude,
        N=_tolist(N),
        P_w=_tolist(P_w),
        cost=design.cost,
        kkt=design.kkt,
        converged=design.converged,
        result=result_name(design.result),
        message=design.message,
        method=design.method,
        iterations=design.iterations,
        wall_time_s=design.wall_time_s,
        spectral_abscissa=design.spectral_abscissa,
        max_pole=design.max_pole,
        multipliers=design.multipliers,
        cost_check=design.cost_check,
    )
    if np.isfinite(design.cost):
        modes = closed_loop_plant_modes(system, (N, P_w), structure=structure)
        s, w = min_sigma_over_frequency(system, (N, P_w), structure=structure)
        m = margins_from_sigma(s)
        entry.update(
            damping=_tolist(modes["damping"]),
            natural_frequencies=_tolist(modes["natural_frequencies"]),
            compensator_poles=[[float(z.real), float(z.imag)] for z in modes["compensator_poles"]],
            sigma_min=s,
            sigma_min_frequency=w,
            gain_margin_db=[float(m["gain_margin_db"][0]), float(m["gain_margin_db"][1])],
            phase_margin_deg=float(m["phase_margin_deg"]),
        )
    if mc is not None:
        entry["moerder_calise"] = mc
    entry["paper"] = _paper_compensator()
    return entry


def paper_fast_design_section(system=None, quick: bool = False, *, bounded: bool = True) -> dict:
    """The ``paper_fast_design`` section of report.json (issue 5, part 5).

    Arguments:
        system: the fast subsystem; default `paper_fast_subsystem()` (printed matrices).
        quick: a short run (iteration budgets cut by about 10x): for smoke tests.
        bounded: also design the bandwidth-bounded variant (all closed-loop
            poles within |lambda| <= 1000), for which the problem has a minimiser.

    Returns:
        dict with ``open_loop_frequencies``, ``lqr`` and ``compensators`` (the
        canonical problem for (1, 3) and (2, 2), then the bounded variants),
        each quantity beside the paper's value.
    """
    t0 = time.perf_counter()
    system = paper_fast_subsystem() if system is None else system
    lqr = full_state_design(system)
    s_lqr, w_lqr = min_sigma_over_frequency(system, lqr.K)
    section = dict(
        open_loop_frequencies=dict(jflex=_tolist(lqr.open_loop_frequencies), paper=_tolist(_paper.OPEN_LOOP_FREQUENCIES)),
        lqr=dict(
            K_Pf=_tolist(lqr.K_Pf), K_Df=_tolist(lqr.K_Df),
            K_Pf_paper=_tolist(_paper.K_PF_PRINTED), K_Df_paper=_tolist(_paper.K_DF_PRINTED),
            damping=_tolist(lqr.damping), damping_paper=_tolist(_paper.LQR_DAMPING),
            natural_frequencies=_tolist(lqr.natural_frequencies),
            sigma_min=s_lqr, sigma_min_frequency=w_lqr, sigma_min_paper_bound=_paper.LQR_SIGMA_MIN_BOUND,
        ),
        compensators=[],
    )
    budget = dict(max_iterations=300, max_inner=30) if quick else dict(max_iterations=1500, max_inner=60)
    mc_iterations = 100 if quick else 1000
    variants = [None] + ([BOUNDED_POLE_MAGNITUDE] if bounded else [])
    for obs in [(1, 3), (2, 2)]:
        structure = CompensatorStructure(obs)
        problem = ltr_problem(system.A, system.B, system.C, lqr.K, obs, CANONICAL["rho"])
        G0, ok = stabilising_start(problem, target_abscissa=-0.05)
        G_mc, it_mc, hist = moerder_calise(problem, G0, margin=CANONICAL["margin"], max_iterations=mc_iterations)
        mc = dict(cost=float(hist[-1]), iterations=it_mc, start_cost=float(hist[0]),
                  note="Moerder-Calise iteration from the same stabilising start (no rho continuation)")
        for bound in variants:
            # The default call's multi-start and polish, from the start computed above.
            design = design_compensator(problem, None, G0, margin=CANONICAL["margin"], max_pole_magnitude=bound,
                                        rho_continuation="portfolio", starts=1 if quick else DEFAULT_STARTS,
                                        polish=not quick, active_set=False if quick else None, **budget)
            entry = compensator_entry(system, design, structure, mc=mc)
            if np.isfinite(design.cost):
                entry["moerder_calise_fixed_point_change"] = moerder_calise_fixed_point_test(
                    problem, design.G, margin=CANONICAL["margin"], max_pole_magnitude=bound)
            section["compensators"].append(entry)
    section["wall_time_s"] = time.perf_counter() - t0
    return section


def write_fig2(out_dir: str, section: dict | None = None, system=None, omegas=None) -> list[str]:
    """Write Fig. 2a (``fig2a_sigma.png``) and Fig. 2b (``fig2b_sigma_min.png``).

    Arguments:
        out_dir: folder for the PNG files (created if needed).
        section: a `paper_fast_design_section` dict (computed if None).
        system: the fast subsystem (default the paper's).
        omegas: frequency grid, rad per unit tau (default 1e-2 to 1e4).

    Returns:
        The two file paths.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    system = paper_fast_subsystem() if system is None else system
    section = paper_fast_design_section(system) if section is None else section
    omegas = np.logspace(-2, 4, 600) if omegas is None else np.asarray(omegas)
    lqr = full_state_design(system)
    curves = [("full-state LQR", np.asarray(return_difference_sigma(system, lqr.K, omegas)), "k")]
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red"]
    for i, c in enumerate(section["compensators"]):
        st = CompensatorStructure(tuple(c["obs_indices"]))
        sig = np.asarray(return_difference_sigma(system, (np.asarray(c["N"]), np.asarray(c["P_w"])), omegas,
                                                 structure=st))
        bound = c.get("max_pole_magnitude")
        label = f"compensator {tuple(c['obs_indices'])}" + ("" if bound is None else f", |pole| <= {bound:g}")
        curves.append((label, sig, colours[i % len(colours)]))
    os.makedirs(out_dir, exist_ok=True)
    paths = [os.path.join(out_dir, "fig2a_sigma.png"), os.path.join(out_dir, "fig2b_sigma_min.png")]

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, sig, col in curves:
        ax.loglog(omegas, sig[:, 0], color=col, label=label)
        ax.loglog(omegas, sig[:, -1], color=col, ls="--")
    ax.set_xlabel("frequency omega (rad per unit of fast time tau)")
    ax.set_ylabel("singular values of I + L(j omega)")
    ax.set_title("Fig. 2a: return difference at the plant input (solid max, dashed min)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, paths[0])

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, sig, col in curves:
        ax.semilogx(omegas, sig[:, -1], color=col, label=label)
    ax.axhline(_paper.COMPENSATOR_SIGMA_MIN, color="grey", ls=":", label="paper: compensator min 0.65 (7.2 rad/s)")
    ax.plot([_paper.COMPENSATOR_SIGMA_MIN_FREQUENCY], [_paper.COMPENSATOR_SIGMA_MIN], "kx")
    ax.set_xlabel("frequency omega (rad per unit of fast time tau)")
    ax.set_ylabel("minimum singular value of I + L(j omega)")
    ax.set_title("Fig. 2b: minimum singular value")
    ax.set_ylim(0, 2.5)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, paths[1])
    return paths
