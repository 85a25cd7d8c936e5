"""jflex.identify on the paper's printed numbers and on simulated motion; writes docs/identification.md.

1. The printed numbers: `jflex.report.identification_section()` (every mass, inertia
   and EI fitted to H'22s, H'21s, mu and the open-loop frequencies, half a unit of
   the last digit as uncertainty), rendered by `identification_markdown`.
2. Measured motion, simulated: the paper-mu arm (EI = 41.7 N m^2) driven by a
   two-joint multisine torque for 0.3 s at 1 kHz, joint angles and tip position with
   Gaussian noise (1e-4 rad, 1e-4 m); EI, payload mass and hub-2 mass fitted from a
   start 5-10 % off, for several noise seeds: errors in units of the reported
   standard errors. Then the same record with a 50 times smaller torque on joint 1
   only, and with no torque: what identify reports as unidentifiable.

Run:  python experiments/identification.py   (about 3 minutes on one core; writes docs/identification.md)
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

import jflex
from jflex.identification import identify, simulated_motion

OUT = pathlib.Path(__file__).resolve().parents[1] / "docs" / "identification.md"
FREE = ("flexural_rigidities", "payload_mass", "hub2_mass")
N, DT, SEEDS = 301, 1e-3, range(6)


def torques(n=N, dt=DT):
    t = np.arange(n) * dt
    return np.stack([0.3 * np.sin(2 * np.pi * 3 * t) + 0.2 * np.sin(2 * np.pi * 11 * t),
                     0.15 * np.sin(2 * np.pi * 5 * t + 1) + 0.1 * np.sin(2 * np.pi * 17 * t)], axis=1)


def fmt(x, spec=".4g"):
    x = np.atleast_1d(np.asarray(x, dtype=float))
    return ", ".join(f"{v:{spec}}" for v in x)


def motion_markdown() -> str:
    truth = jflex.ArmParams.paper_mu()
    start = truth.replace(flexural_rigidities=truth.flexural_rigidities * 1.05, payload_mass=0.11, hub2_mass=0.21)
    u = torques()
    lines = ["## 2. Simulated motion: recovery of EI, payload mass and hub-2 mass", "",
             f"Truth: `ArmParams.paper_mu()` (EI = {fmt(truth.flexural_rigidities)} N m^2, m_p = 0.1 kg, "
             f"m_h2 = 0.2 kg). Record: {N} samples at 1 kHz ({(N - 1) * DT:.1f} s) of a multisine torque on both "
             "joints (0.3 sin 2pi3t + 0.2 sin 2pi11t, 0.15 sin(2pi5t + 1) + 0.1 sin 2pi17t N m) from rest at q = 0, "
             "simulated by `jflex.simulate` (adaptive Merson, rtol 1e-9), noise 1e-4 rad on q and 1e-4 m on the tip. "
             "Fit: `identify(start, data, free=('flexural_rigidities', 'payload_mass', 'hub2_mass'))` from EI + 5 %, "
             "m_p = 0.11, m_h2 = 0.21 (one Merson step per sample; initial angles fitted as nuisance).", "",
             "| seed | EI1 | EI2 | m_p | m_h2 | z = (fit - truth) / SE | chi2/dof | steps | s |",
             "|---|---|---|---|---|---|---|---|---|"]
    zs = []
    for seed in SEEDS:
        data = simulated_motion(truth, u, DT, seed=seed)
        t0 = time.perf_counter()
        res = identify(start, data, free=FREE)
        wall = time.perf_counter() - t0
        z = np.concatenate([np.atleast_1d((np.asarray(getattr(res.params, f)) - np.asarray(getattr(truth, f)))
                                          / res.standard_errors[f]) for f in FREE])
        zs.append(z)
        ei, se = res.params.flexural_rigidities, res.standard_errors["flexural_rigidities"]
        lines.append(f"| {seed} | {ei[0]:.3f} +- {se[0]:.3f} | {ei[1]:.3f} +- {se[1]:.3f} | "
                     f"{float(res.params.payload_mass):.5f} +- {res.standard_errors['payload_mass']:.5f} | "
                     f"{float(res.params.hub2_mass):.5f} +- {res.standard_errors['hub2_mass']:.5f} | "
                     f"{fmt(z, '+.2f')} | {res.reduced_chi2:.3f} | {res.num_steps} | {wall:.1f} |")
        if not res.converged:
            lines.append(f"| | not converged: {res.message} | | | | | | | |")
    zs = np.array(zs)
    lines += ["", f"Over {len(SEEDS)} seeds x 4 parameters: |z| <= 1 for {np.mean(np.abs(zs) <= 1):.0%}, "
                  f"<= 2 for {np.mean(np.abs(zs) <= 2):.0%} (normal: 68 %, 95 %); RMS z = {np.sqrt(np.mean(zs**2)):.2f}; "
                  f"max |z| = {np.abs(zs).max():.2f}. (The first fit includes the compilation; times in s on a shared 2-core machine.)", ""]
    lines += ["### Excitations that do not determine the parameters", "",
              "| record | converged | relative SE (EI1, EI2, m_p, m_h2) | singular values | unidentifiable combinations |",
              "|---|---|---|---|---|"]
    t = np.arange(N) * DT
    cases = {
        "half-sine 0.05 N m on joint 1 only": np.stack([0.05 * np.sin(np.pi * t / 0.3), 0 * t], axis=1),
        "half-sine 1e-3 N m on joint 1 only": np.stack([1e-3 * np.sin(np.pi * t / 0.3), 0 * t], axis=1),
        "no torque": np.zeros((N, 2)),
    }
    for name, uc in cases.items():
        res = identify(start, simulated_motion(truth, uc, DT, seed=0), free=FREE)
        rel = np.concatenate([np.atleast_1d(res.relative_standard_errors[f]) for f in FREE])
        combos = "; ".join(", ".join(f"{c:+.2f} {k}" for k, c in d.items()) for d in res.unidentifiable) or "none"
        lines.append(f"| {name} | {res.converged} | {fmt(rel, '.3g')} | {fmt(res.singular_values, '.3g')} | {combos} |")
    lines += ["", "A combination is listed when its standard error in log units exceeds 0.5 (`max_log_error`) or its "
                  "singular value is below 1e-9 of the largest. With the 1e-3 N m excitation the record sits within "
                  "the noise, so the fit wanders (not converged within 100 steps) and every combination is reported; "
                  "with no torque the Jacobian is zero.", ""]
    return "\n".join(lines)


def main() -> int:
    t0 = time.perf_counter()
    section = jflex.report.identification_section()
    parts = ["# Identification (`jflex.identify`)", "",
             "Generated by `python experiments/identification.py`; every number below is printed by it.", "",
             jflex.report.identification_markdown(section).replace("## Identification:", "## 1. Printed numbers:"),
             "Residual of every printed entry (model - printed, in half-units of its last digit):", "",
             "| entry | printed | fitted model | residual |", "|---|---|---|---|"]
    for label, e in section["fit"]["entries"].items():
        parts.append(f"| {label} | {e['printed']:.4g} | {e['model']:.5g} | {e['residual_in_uncertainties']:+.2f} |")
    parts += ["", motion_markdown(), f"Total run time {time.perf_counter() - t0:.0f} s.", ""]
    text = "\n".join(parts)
    OUT.write_text(text)
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
