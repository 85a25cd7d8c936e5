"""Differentiable matrix equations and spectral quantities: Lyapunov (eq. 21-22), Riccati and LQR (eq. 15), the spectral abscissa, modal damping, the trust-region step, golden-section search."""

from ._golden import GOLDEN as GOLDEN
from ._golden import golden_section_search as golden_section_search
from ._lyapunov import kron_factor as kron_factor
from ._lyapunov import kron_solve as kron_solve
from ._lyapunov import solve_lyapunov as solve_lyapunov
from ._riccati import CARE_RESIDUAL_TOLERANCE as CARE_RESIDUAL_TOLERANCE
from ._riccati import lqr as lqr
from ._riccati import riccati_residual as riccati_residual
from ._riccati import solve_care as solve_care
from ._spectral import is_stable as is_stable
from ._spectral import modal_damping as modal_damping
from ._spectral import spectral_abscissa as spectral_abscissa
from ._trust_region import trust_region_step as trust_region_step
from ._trust_region import trust_region_step_eigh as trust_region_step_eigh
from ._trust_region import TrustRegionUpdate as TrustRegionUpdate
