"""Every number the paper prints, in one place.

Siciliano, Prasad and Calise, "Design of a Composite Controller for a Two-Link
Flexible Manipulator", Section 4 (case study). The values are copied from the
scanned text as printed; where ``../shared/paper/NOTES.md`` (and jflex's own
checks) identify a misprint, the corrected value is given beside the printed one
and the docstring of the constant says which entry differs and why.

These constants are used by the report and as *targets* in the tests; they are
never used as the expected output of the code that produced them.
"""

from __future__ import annotations

import numpy as np

#: Perturbation parameter mu = 1/k11 printed in Section 4 (eq. 4).
MU = 0.0503

#: H'_{22,s} at q2 = 0, as printed (Section 4, used in eq. 14b).
H22P = np.array(
    [
        [3.17e2, -3.15e2, -5.30, -2.55],
        [-4.60e3, 7.06e3, 4.83e1, 2.33e1],
        [-7.17e1, 4.47e1, 1.91e2, 2.04e1],
        [-2.17e3, 1.35e3, 1.28e3, 4.54e3],
    ]
)

#: H'_{21,s} at q2 = 0, as printed (Section 4, used in eq. 14b).
H21P = np.array(
    [
        [-2.27e1, -3.59e2],
        [-1.93e2, 7.46e3],
        [-2.06e-1, -5.40e1],
        [-6.26, 1.07e3],
    ]
)

#: LQR weights of the full-state fast design (Section 4): Q = diag(...), R = I.
LQR_Q_DIAG = np.array([0.0, 0.0, 0.0, 0.0, 0.015, 0.0, 0.005, 0.0005])
LQR_R = np.eye(2)

#: K_Pf as printed (eq. 15). Entry (2, 2) is printed -2.02e-1; the LQR on the
#: printed matrices gives +2.02e-1 (a sign misprint, NOTES.md).
K_PF_PRINTED = np.array(
    [
        [4.13e-2, -1.99e-2, -9.06e-2, -4.25e-2],
        [-4.38e-1, -2.02e-1, 5.29e-1, 1.33],
    ]
)
#: K_Df as printed (eq. 15). Entry (2, 4) is printed -1.01e-1; the LQR on the
#: printed matrices gives about -1.0e-2 (an exponent misprint, NOTES.md).
K_DF_PRINTED = np.array(
    [
        [-1.10e-1, -5.42e-3, 1.31e-2, 4.05e-4],
        [-3.85e-2, 1.15e-2, -7.21e-2, -1.01e-1],
    ]
)
#: (row, column) entries (0-based) of K_Pf and K_Df that are misprinted.
K_PF_MISPRINTS = ((1, 1),)
K_DF_MISPRINTS = ((1, 3),)
K_PF_CORRECTED = K_PF_PRINTED.copy()
K_PF_CORRECTED[1, 1] = 2.02e-1
K_DF_CORRECTED = K_DF_PRINTED.copy()
K_DF_CORRECTED[1, 3] = -1.0e-2

#: Open-loop fast frequencies sqrt(eig(H'22s)), rad per unit of tau (Section 4).
OPEN_LOOP_FREQUENCIES = np.array([10.3, 13.6, 67.4, 85.3])
#: Closed-loop damping ratios of the full-state LQR design, by mode frequency.
LQR_DAMPING = np.array([0.23, 0.25, 0.22, 0.31])

#: Fixed-order compensator (p = 4, rho = 1e-6): damping ratios, sigma_min of the
#: return difference and the frequency where it is reached, margins (Section 4).
COMPENSATOR_RHO = 1.0e-6
COMPENSATOR_ORDER = 4
COMPENSATOR_DAMPING = np.array([0.17, 0.25, 0.25, 0.26])
COMPENSATOR_SIGMA_MIN = 0.65
COMPENSATOR_SIGMA_MIN_FREQUENCY = 7.2
COMPENSATOR_GAIN_MARGIN_DB = (-4.4, 9.2)
COMPENSATOR_PHASE_MARGIN_DEG = 38.0
#: Full-state design: sigma_min >= 1, so -6 dB < GM < inf and PM = +-60 deg.
LQR_SIGMA_MIN_BOUND = 1.0

#: The compensator gains N (p x 4) and P_w (p x 2) as printed. They do not
#: stabilise the augmented loop of eq. (20) under any reading tried (NOTES.md).
N_PRINTED = np.array(
    [
        [3.07e4, -1.19e3, 1.08e3, -1.95e3],
        [-2.95e3, 1.07e3, -1.67e3, 5.89e2],
        [1.05e3, -3.87e2, 4.50e2, -4.74e2],
        [1.88e4, -6.83e3, 1.07e4, -3.84e3],
    ]
)
P_W_PRINTED = np.array(
    [
        [-9.28e3, -1.04e3],
        [9.88e3, 1.42e3],
        [-3.28e3, -3.97e3],
        [-6.26e4, -8.94e3],
    ]
)

#: Slow control (eq. 13): K_P = 2.25 I, K_D = 3 I (double pole at -1.5).
SLOW_KP = 2.25
SLOW_KD = 3.0

#: Manoeuvre of Section 4: q_d from (0, -pi/2) to (0, 0) rad in T = 4 s,
#: controller sampling 1 ms.
MANOEUVRE_Q0 = (0.0, -np.pi / 2)
MANOEUVRE_QF = (0.0, 0.0)
MANOEUVRE_T = 4.0
CONTROL_PERIOD = 1.0e-3

#: Case-study data of Section 4 (link mass 0.2 kg: see NOTES.md).
LINK_LENGTH = 1.0
LINK_MASS = 0.2
HUB2_MASS = 0.2
PAYLOAD_MASS = 0.1
LINK_INERTIA = 0.066
HUB_INERTIA = 0.1
PAYLOAD_INERTIA = 0.0005
FLEXURAL_RIGIDITY = 1.0

#: The hub mass at joint 2 that the printed H'22s and H'21s imply (kg). With the
#: stated 0.2 kg the model's primed matrices are off by factors of 1 to 4; with
#: 1 kg (and the printed link inertia 0.066 in place of m l^2/3) every entry is
#: reproduced to the printed digits (docs/model_vs_paper.md). This is jflex's
#: inference, not a printed number.
HUB2_MASS_IMPLIED = 1.0
