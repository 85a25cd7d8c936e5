"""The closed-form derivatives behind `jflex.design`'s costs and barriers: the eigen-basis value, gradient and Hessian of the LTR cost and of the barrier terms (eq. 22c), the Kronecker derivatives of the H2 cost, and their numerical tolerances."""

from ._h2 import h2_derivatives as h2_derivatives
from ._h2 import h2_moerder_calise_gain as h2_moerder_calise_gain
from ._ltr import ltr_gradient as ltr_gradient
from ._ltr import lyapunov_pair as lyapunov_pair
from ._ltr_derivatives import cayley_transform as cayley_transform
from ._ltr_derivatives import cost_derivatives as cost_derivatives
from ._ltr_derivatives import derivatives as derivatives
from ._ltr_derivatives import eig_solve_stacked as eig_solve_stacked
from ._ltr_derivatives import eigen_factor as eigen_factor
from ._ltr_derivatives import EIGEN_RESIDUAL_TOLERANCE as EIGEN_RESIDUAL_TOLERANCE
from ._ltr_derivatives import eigen_term_derivatives as eigen_term_derivatives
from ._ltr_derivatives import EigenFactor as EigenFactor
from ._ltr_derivatives import eigenvector_condition as eigenvector_condition
from ._ltr_derivatives import EIGENVECTOR_CONDITION_LIMIT as EIGENVECTOR_CONDITION_LIMIT
from ._ltr_derivatives import kron_derivatives as kron_derivatives
from ._ltr_derivatives import log_trace_derivatives as log_trace_derivatives
from ._ltr_derivatives import REFINEMENT_TOLERANCE as REFINEMENT_TOLERANCE
from ._ltr_derivatives import shifted_factor as shifted_factor
from ._ltr_derivatives import term_derivatives as term_derivatives
from ._ltr_derivatives import term_values as term_values
from ._ltr_derivatives import TermValues as TermValues
