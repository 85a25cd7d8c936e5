"""The reproduction report: report.json sections, report.md, the model comparison.

Each part of the reproduction contributes one section: ``model`` (this module),
``paper_fast_design`` (`jflex.report`), ``simulation``
(`jflex.report`). `write_report` writes report.json and a readable
report.md that puts every paper number beside jflex's.
"""

from __future__ import annotations

import json
import os

import numpy as np

from ..model import ArmParams, arm_model, two_time_scale
from ..model import paper as _paper
from ..batch import atomic_write
from ._io import to_jsonable


def model_section(params: ArmParams | None = None) -> dict:
    """The ``model`` section of report.json: the model's numbers beside the paper's.

    Arguments:
        params: the arm (default: the stated case-study data, EI = 1 N m^2).

    Returns:
        A dict with ``mu``, ``clamped_frequencies_rad_s`` (2x2 [link, mode]),
        ``H22p``, ``H21p`` (at q2 = 0), ``fast_open_loop_frequencies`` (the four
        sqrt(eig(H'22s)), fast time scale), each with its ``paper_*`` counterpart
        where the paper prints one, and the stiffened ``paper_mu_arm``.
    """
    params = ArmParams() if params is None else params
    model = arm_model(params)
    ts = two_time_scale(model, 0.0)
    fast = np.sort(np.sqrt(np.linalg.eigvals(np.asarray(ts.H22p)).real))
    paper_fast = np.sort(np.sqrt(np.linalg.eigvals(_paper.H22P).real))
    stiff = ArmParams.paper_mu()
    stiff_ts = two_time_scale(arm_model(stiff), 0.0)
    implied = ArmParams.paper_implied()
    implied_model = arm_model(implied)
    implied_ts = two_time_scale(implied_model, 0.0)
    implied_fast = np.sort(np.sqrt(np.linalg.eigvals(np.asarray(implied_ts.H22p)).real))
    return to_jsonable(
        {
            "mu": float(ts.mu),
            "paper_mu": _paper.MU,
            "clamped_frequencies_rad_s": np.asarray(model.modes.omega),
            "clamped_frequencies_hz": np.asarray(model.modes.frequencies_hz),
            "stiffness": np.asarray(model.modes.stiffness),
            "beta_l": np.asarray(model.modes.beta * params.link_lengths[:, None]),
            "H22p": np.asarray(ts.H22p),
            "paper_H22p": _paper.H22P,
            "H21p": np.asarray(ts.H21p),
            "paper_H21p": _paper.H21P,
            "fast_open_loop_frequencies": fast,
            "paper_fast_open_loop_frequencies": _paper.OPEN_LOOP_FREQUENCIES,
            "paper_fast_open_loop_frequencies_from_printed_H22p": paper_fast,
            "fast_frequency_ratio_paper_over_jflex": paper_fast / fast,
            "H22p_sign_pattern_matches_paper": bool(
                np.array_equal(np.sign(np.asarray(ts.H22p)), np.sign(_paper.H22P))
            ),
            "paper_mu_arm": {
                "flexural_rigidities": np.asarray(stiff.flexural_rigidities),
                "mu": float(stiff_ts.mu),
                "clamped_frequencies_rad_s": np.asarray(arm_model(stiff).modes.omega),
            },
            "paper_implied_arm": {
                "description": "hub mass at joint 2 of 1 kg and link inertia 0.066 (inferred, "
                "docs/model_vs_paper.md), EI scaled to the printed mu",
                "hub2_mass": float(implied.hub2_mass),
                "flexural_rigidities": np.asarray(implied.flexural_rigidities),
                "mu": float(implied_ts.mu),
                "H22p": np.asarray(implied_ts.H22p),
                "H21p": np.asarray(implied_ts.H21p),
                "fast_open_loop_frequencies": implied_fast,
                "max_relative_deviation_H22p": float(np.max(np.abs(np.asarray(implied_ts.H22p) / _paper.H22P - 1))),
                "max_relative_deviation_H21p": float(np.max(np.abs(np.asarray(implied_ts.H21p) / _paper.H21P - 1))),
            },
        }
    )


def _fmt(x, digits=4):
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, (int, float)):
        if x != 0 and (abs(x) < 1e-3 or abs(x) >= 1e4):
            return f"{x:.{digits - 1}e}"
        return f"{x:.{digits}g}"
    if isinstance(x, list):
        return "[" + ", ".join(_fmt(v, digits) for v in x) + "]"
    return str(x)


def _matrix_md(rows: list[list[float]]) -> str:
    return "<br>".join(" ".join(f"{v: .3g}" for v in row) for row in rows)


def model_markdown(section: dict) -> str:
    """The model part of report.md: a table of jflex's numbers beside the paper's."""
    s = section
    imp = s["paper_implied_arm"]
    lines = [
        "## Model (paper Section 2, case study of Section 4)",
        "",
        "| quantity | jflex, stated data (EI = 1 N m^2) | jflex, paper-implied arm (m_h2 = 1 kg) | paper |",
        "|---|---|---|---|",
        f"| mu = 1/min k_ij | {_fmt(s['mu'])} | {_fmt(imp['mu'])} (EI scaled to "
        f"{_fmt(imp['flexural_rigidities'][0])}) | {_fmt(s['paper_mu'])} |",
        f"| clamped frequencies, link 1 (rad/s) | {_fmt(s['clamped_frequencies_rad_s'][0])} | | not printed |",
        f"| clamped frequencies, link 2 (rad/s) | {_fmt(s['clamped_frequencies_rad_s'][1])} | | not printed |",
        f"| fast open-loop frequencies sqrt(eig H'22s) | {_fmt(s['fast_open_loop_frequencies'])} | "
        f"{_fmt(imp['fast_open_loop_frequencies'])} | {_fmt(s['paper_fast_open_loop_frequencies'])} |",
        f"| H'22s (q2 = 0) | {_matrix_md(s['H22p'])} | {_matrix_md(imp['H22p'])} | {_matrix_md(s['paper_H22p'])} |",
        f"| H'21s (q2 = 0) | {_matrix_md(s['H21p'])} | {_matrix_md(imp['H21p'])} | {_matrix_md(s['paper_H21p'])} |",
        f"| sign pattern of H'22s matches | {_fmt(s['H22p_sign_pattern_matches_paper'])} | yes | |",
        "",
        f"The paper-implied arm reproduces the printed H'22s and H'21s to "
        f"{100 * max(imp['max_relative_deviation_H22p'], imp['max_relative_deviation_H21p']):.2f} % "
        "(the printed numbers have three digits); the printed mu = 0.0503 is not explained with EI = 1.",
        "",
        f"The `paper_mu` arm (EI = {_fmt(s['paper_mu_arm']['flexural_rigidities'][0])} N m^2 on both links) "
        f"has mu = {_fmt(s['paper_mu_arm']['mu'])} and the same primed matrices (EI scales K and mu only).",
        "",
    ]
    return "\n".join(lines)


def design_markdown(section: dict) -> str:
    """The fast-design part of report.md (Section 3-4, Fig. 2): LQR and compensators beside the paper."""
    lqr = section["lqr"]
    ol = section["open_loop_frequencies"]
    lines = [
        "## Fast design on the printed H'22s, H'21s (Section 4, Fig. 2)",
        "",
        "| quantity | jflex | paper |",
        "|---|---|---|",
        f"| open-loop frequencies (rad per unit tau) | {_fmt(ol['jflex'])} | {_fmt(ol['paper'])} |",
        f"| LQR K_Pf | {_matrix_md(lqr['K_Pf'])} | {_matrix_md(lqr['K_Pf_paper'])} |",
        f"| LQR K_Df | {_matrix_md(lqr['K_Df'])} | {_matrix_md(lqr['K_Df_paper'])} |",
        f"| LQR damping ratios | {_fmt(lqr['damping'], 3)} | {_fmt(lqr['damping_paper'], 3)} |",
        f"| LQR min singular value of I + L | {_fmt(lqr['sigma_min'])} at {_fmt(lqr['sigma_min_frequency'])} rad/tau "
        f"| >= {_fmt(lqr['sigma_min_paper_bound'])} |",
        "",
        "Printed K_Pf(2,2) = -0.202 and K_Df(2,4) = -0.101 are misprints (the LQR gives +0.202 and -0.0101).",
        "",
        "Fixed-order compensators (p = 4, rho = 1e-6); the paper's row is its printed outcome. Frequencies in rad "
        "per unit of the fast time tau.",
        "",
        "| obs. indices | formulation | J (eq. 21) | KKT residual | converged | damping | sigma_min (at rad/tau) "
        "| GM (dB) | PM (deg) | abscissa | method, time |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in section["compensators"]:
        bound = c.get("max_pole_magnitude")
        form = c["formulation"] + (f", margin {_fmt(c['margin'])}" if c.get("margin") else "")
        if bound is not None:
            form += f", all poles within |s| <= {_fmt(bound)}"
        gm = c.get("gain_margin_db")
        lines.append(
            f"| {tuple(c['obs_indices'])} | {form} | {_fmt(c['cost'])} | {_fmt(c['kkt'], 2)} | "
            f"{_fmt(bool(c['converged']))} | {_fmt(c.get('damping'), 3)} | {_fmt(c.get('sigma_min'), 3)} "
            f"({_fmt(c.get('sigma_min_frequency'), 3)}) | {_fmt(gm, 3)} | {_fmt(c.get('phase_margin_deg'), 3)} | "
            f"{_fmt(c['spectral_abscissa'], 3)} | {c['method']}, {_fmt(c['wall_time_s'], 3)} s |"
        )
    paper = section["compensators"][0]["paper"] if section["compensators"] else None
    if paper is not None:
        lines.append(
            f"| paper | (1, 3) implied | - | - | - | {_fmt(paper['damping'], 3)} | {_fmt(paper['sigma_min'])} "
            f"({_fmt(paper['sigma_min_frequency'])}) | {_fmt(paper['gain_margin_db'])} | "
            f"+-{_fmt(paper['phase_margin_deg'])} | - | - |"
        )
    mcs = [(tuple(c["obs_indices"]), c["moerder_calise"]) for c in section["compensators"] if "moerder_calise" in c]
    if mcs:
        lines += ["", "Moerder-Calise iteration from the same stabilising start (cross-check):", ""]
        seen = set()
        for obs, mc in mcs:
            if obs in seen:
                continue
            seen.add(obs)
            lines.append(
                f"- {obs}: J = {_fmt(mc['cost'])} after {mc['iterations']} iterations (start J = {_fmt(mc['start_cost'])})"
            )
    fps = [(tuple(c["obs_indices"]), c.get("max_pole_magnitude"), c["moerder_calise_fixed_point_change"])
           for c in section["compensators"] if "moerder_calise_fixed_point_change" in c]
    if fps:
        lines += ["", "Fixed-point test: relative change of J after one Moerder-Calise step started at each design "
                  "(below 1e-6 at a stationary point):", ""]
        for obs, bound, change in fps:
            where = "" if bound is None else f", |pole| <= {_fmt(bound)}"
            lines.append(f"- {obs}{where}: {change:.2e}")
    lines += [
        "",
        "![Fig. 2a](fig2a_sigma.png)",
        "",
        "![Fig. 2b](fig2b_sigma_min.png)",
        "",
    ]
    return "\n".join(lines)


def write_report(out_dir: str, sections: dict, markdown_parts: list[str]) -> tuple[str, str]:
    """Write ``report.json`` (the sections) and ``report.md`` (the parts) into out_dir.

    Arguments:
        out_dir: output folder (created if needed).
        sections: the report.json content, one key per section.
        markdown_parts: the report.md text, one string per section.

    Returns:
        The paths of report.json and report.md.
    """
    os.makedirs(out_dir, exist_ok=True)
    json_path = os.path.join(out_dir, "report.json")
    md_path = os.path.join(out_dir, "report.md")
    with atomic_write(json_path) as f:
        json.dump(to_jsonable(sections), f, indent=2)
    header = [
        "# jflex reproduction report",
        "",
        "Siciliano, Prasad and Calise, *Design of a Composite Controller for a Two-Link Flexible "
        "Manipulator*, reproduced with jflex. Every paper number stands beside jflex's; where they "
        "differ, docs/reproduction.md in the jflex repository says why as far as it is known.",
        "",
    ]
    with atomic_write(md_path) as f:
        f.write("\n".join(header + markdown_parts) + "\n")
    return json_path, md_path
