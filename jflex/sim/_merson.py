"""The Runge-Kutta-Merson method as a diffrax solver (paper Section 4).

The paper integrates eq. (1) with "a fifth order Runge-Kutta-Merson method". The
Merson method (Merson 1957) is a 4th-order explicit Runge-Kutta method with five
stages whose extra stage gives an embedded error estimate (an estimate Merson
argued to be 5th order for linear problems, hence the paper's wording):

     0  |
    1/3 | 1/3
    1/3 | 1/6   1/6
    1/2 | 1/8   0    3/8
     1  | 1/2   0   -3/2    2
    ----+---------------------------
        | 1/6   0    0     2/3   1/6      (4th-order solution)
        | 1/10  0    3/10  2/5   1/5      (3rd-order companion)

so the error estimate is err = (1/30) (2 k1 - 9 k3 + 8 k4 - k5) (the difference of
the two rows). The method is neither FSAL nor SSAL. Dense output uses third-order
Hermite interpolation (as diffrax's Bosh3); `jflex.simulate` saves only at the
ends of the control intervals, so the interpolant is never needed there.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import numpy as np
from diffrax import AbstractERK, ButcherTableau
from diffrax._local_interpolation import ThirdOrderHermitePolynomialInterpolation

_B_SOL = np.array([1 / 6, 0.0, 0.0, 2 / 3, 1 / 6])
_B_COMPANION = np.array([1 / 10, 0.0, 3 / 10, 2 / 5, 1 / 5])

_merson_tableau = ButcherTableau(
    a_lower=(
        np.array([1 / 3]),
        np.array([1 / 6, 1 / 6]),
        np.array([1 / 8, 0.0, 3 / 8]),
        np.array([1 / 2, 0.0, -3 / 2, 2.0]),
    ),
    b_sol=_B_SOL,
    b_error=_B_SOL - _B_COMPANION,
    c=np.array([1 / 3, 1 / 3, 1 / 2, 1.0]),
)


class Merson(AbstractERK):
    """Runge-Kutta-Merson 4(3) method ("Kutta-Merson"), the paper's integrator.

    4th-order explicit Runge-Kutta method with five stages and an embedded
    error estimate err = (1/30)(2 k1 - 9 k3 + 8 k4 - k5) for adaptive step sizing
    (use it with `diffrax.PIDController`, or with a constant step). Third-order
    Hermite interpolation for dense output.

    **Arguments:** None.
    """

    tableau: ClassVar[ButcherTableau] = _merson_tableau
    interpolation_cls: ClassVar[Callable[..., ThirdOrderHermitePolynomialInterpolation]] = (
        ThirdOrderHermitePolynomialInterpolation.from_k
    )

    def order(self, terms):
        """The order of the propagated solution: 4."""
        del terms
        return 4
