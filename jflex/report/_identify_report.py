"""The ``identification`` section of report.json: which arm explains the paper's printed numbers.

`identification_section` fits every mass, inertia and flexural rigidity of the arm
(`jflex.identify`, from the stated case-study data) to the numbers Section 4 prints
for the model at q2 = 0 (H'22,s, H'21,s, mu, the open-loop fast frequencies), each
with half a unit of its last printed digit as uncertainty, and repeats the fit with
mu left out to show what the primed matrices alone cannot determine (the common
scale of EI). `identification_markdown` renders it for report.md.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ..identification import PaperTargets, identify, paper_targets
from ..model import ArmParams
from ._io import to_jsonable

#: The fields fitted to the printed numbers: every mass, inertia and rigidity (lengths fixed).
PAPER_FREE = ("link_masses", "hub2_mass", "payload_mass", "hub_inertias", "payload_inertia",
              "flexural_rigidities")

#: Young's modulus and density of aluminium, for reading EI / rho as a cross-section (Pa, kg/m^3).
ALUMINIUM_E, ALUMINIUM_RHO = 70e9, 2700.0


def _fit_summary(result, targets, stated: ArmParams) -> dict:
    r = np.asarray(result.residuals)
    values = np.asarray(targets.values)
    finite = np.isfinite(np.asarray(targets.uncertainty))
    # (an entry given no weight, infinite uncertainty, has residual 0 and no model value here)
    model = np.where(finite, values + r * np.where(finite, np.asarray(targets.uncertainty), 0.0), np.nan)
    entries = {
        label: {"printed": float(v), "model": float(m), "residual_in_uncertainties": float(x)}
        for label, v, m, x in zip(targets.labels, values, model, r)
    }
    fitted = {name: np.asarray(getattr(result.params, name)) for name in result.free}
    return {
        "converged": result.converged,
        "message": result.message,
        "steps": result.num_steps,
        "free": list(result.free),
        "fitted": fitted,
        "stated": {name: np.asarray(getattr(stated, name)) for name in result.free},
        "standard_errors": result.standard_errors,
        "relative_standard_errors": result.relative_standard_errors,
        "chi2": result.chi2,
        "dof": result.dof,
        "reduced_chi2": result.reduced_chi2,
        "entries": entries,
        "entries_outside_rounding": [lab for lab, x, f in zip(targets.labels, r, finite) if f and abs(x) > 1.0],
        "entries_outside_3_roundings": [lab for lab, x, f in zip(targets.labels, r, finite) if f and abs(x) > 3.0],
        "worst_entry": targets.labels[int(np.argmax(np.abs(r)))],
        "worst_residual_in_uncertainties": float(np.max(np.abs(r))),
        "singular_values": result.singular_values,
        "parameter_labels": list(result.parameter_labels),
        "unidentifiable": list(result.unidentifiable),
        "identifiable": result.identifiable,
    }


def identification_section(params0: ArmParams | None = None) -> dict:
    """The ``identification`` section: the arm fitted to the paper's printed numbers.

    Arguments:
        params0: the starting arm (default: the stated case-study data, EI = 1 N m^2).

    Returns:
        A JSON-serialisable dict: ``fit`` (all 29 printed numbers: fitted
        parameters beside the stated ones, standard errors, the residual of every
        printed entry in units of its uncertainty, the entries outside the printed
        rounding, the singular values of the scaled Jacobian, the unidentifiable
        combinations), ``without_mu`` (the same fit with mu given no weight), and
        ``explains_every_printed_number`` (every |residual| <= 1, i.e. every
        printed number is the fitted model's value rounded), ``link_radius_of_gyration_mm_if_aluminium``
        (sqrt(EI / rho / (E / rho_Al)): the section that the fitted EI and density
        would need in aluminium, a plausibility check), ``wall_time_s``.
    """
    import time

    start = time.perf_counter()
    stated = ArmParams()
    params0 = stated if params0 is None else params0
    targets = paper_targets()
    result = identify(params0, targets, free=PAPER_FREE)
    fit = _fit_summary(result, targets, stated)
    # Without mu: an infinite uncertainty gives it no weight (same shapes, the compiled fit is reused).
    unc = np.asarray(targets.uncertainty).copy()
    unc[targets.labels.index("mu")] = np.inf
    no_mu_targets = PaperTargets(targets.values, jnp.asarray(unc), targets.labels, targets.groups)
    no_mu = _fit_summary(identify(params0, no_mu_targets, free=PAPER_FREE), no_mu_targets, stated)
    ei = np.asarray(result.params.flexural_rigidities)
    rho = np.asarray(result.params.link_densities)
    r_gyr = np.sqrt(ei / rho / (ALUMINIUM_E / ALUMINIUM_RHO)) * 1e3
    return to_jsonable({
        "data": "printed H'22s, H'21s, mu and open-loop frequencies (Section 4, q2 = 0), uncertainty half a unit "
                "of the last printed digit",
        "fit": fit,
        "without_mu": no_mu,
        "explains_every_printed_number": not fit["entries_outside_rounding"],
        "link_radius_of_gyration_mm_if_aluminium": r_gyr,
        "wall_time_s": time.perf_counter() - start,
    })


def _fmt(x) -> str:
    x = np.asarray(x, dtype=float)
    if x.ndim == 0:
        return f"{float(x):.4g}"
    return ", ".join(f"{v:.4g}" for v in x)


def identification_markdown(section: dict) -> str:
    """report.md's part for the ``identification`` section (a table of the fit and the verdict)."""
    fit = section["fit"]
    lines = ["## Identification: the arm that explains the printed numbers", "",
             (f"Fit of every mass, inertia and EI (`jflex.identify`, Levenberg-Marquardt) to the 29 numbers "
             f"Section 4 prints (H'22s, H'21s, mu, fast open-loop frequencies), each with half a unit of its "
             f"last digit as uncertainty. Converged: {fit['converged']} ({fit['steps']} steps); "
             f"chi2 = {fit['chi2']:.3g} on {fit['dof']} degrees of freedom."), "",
             "| parameter | stated | fitted | standard error |", "|---|---|---|---|"]
    for name in fit["free"]:
        lines.append(f"| {name} | {_fmt(fit['stated'][name])} | {_fmt(fit['fitted'][name])} | "
                     f"{_fmt(fit['standard_errors'][name])} |")
    outside = ", ".join(f"{lab} ({fit['entries'][lab]['residual_in_uncertainties']:+.2f})"
                        for lab in fit["entries_outside_rounding"])
    lines += ["", f"- Every printed number explained to its rounding: {section['explains_every_printed_number']}"
                  + (f"; outside it: {outside}" if outside else "") + ".",
              f"- Worst entry: {fit['worst_entry']} at {fit['worst_residual_in_uncertainties']:.2f} half-units.",
              (f"- Singular values of the scaled Jacobian: {_fmt(fit['singular_values'])}; unidentifiable "
              f"combinations: {fit['unidentifiable'] or 'none'}."),
              (f"- Without mu: unidentifiable {section['without_mu']['unidentifiable']} (the primed matrices "
              f"depend on EI2 / EI1 only)."),
              (f"- The fitted EI and link density would need, in aluminium, a section radius of gyration of "
              f"{_fmt(section['link_radius_of_gyration_mm_if_aluminium'])} mm."), ""]
    return "\n".join(lines)
