"""Fast-control design: the full-state LQR (eq. 15), the fixed-order compensator's LTR problem (eq. 17-27)
and the fixed-order H2 problem of any plant in LFT form, the spectral constraints as objects, the solvers
behind one interface (barrier Newton, face Newton, optax, Moerder-Calise) and one driver, the strategies
that wrap them, the one result `Design` with its status and KKT certificate, and the robustness measures.

What a script needs is here; the machinery is in three public submodules: `jflex.design.solvers` (the
driver's parts, barrier functions, presets and constants, results in words), `jflex.design.constraints`
(the cluster forms of the spectral constraints and the active-set face method) and
`jflex.design.derivatives` (the closed-form derivatives of the costs and barriers).
"""

from ._constraints import PoleBound as PoleBound
from ._constraints import SpectralConstraints as SpectralConstraints
from ._constraints import StabilityMargin as StabilityMargin
from ._lqr import FullStateDesign as FullStateDesign
from ._lqr import full_state_design as full_state_design
from ._lqr import paper_lqr_weights as paper_lqr_weights
from ._ltr import CompensatorStructure as CompensatorStructure
from ._ltr import LTRProblem as LTRProblem
from ._ltr import closed_loop as closed_loop
from ._ltr import cost_check as cost_check
from ._ltr import ltr_cost as ltr_cost
from ._ltr import ltr_problem as ltr_problem
from ._ltr import paper_ltr_problem as paper_ltr_problem
from ._optimise import DEFAULT_STARTS as DEFAULT_STARTS
from ._optimise import KKT_TOLERANCE as KKT_TOLERANCE
from ._solution import Design as Design
from ._solution import stack_designs as stack_designs
from ._optimise import certify as certify
from ._optimise import ltr_controller as ltr_controller
from ._optimise import design_compensator as design_compensator
from ._optimise import kkt_residual as kkt_residual
from ._optimise import moerder_calise as moerder_calise
from ._optimise import perturbed_starts as perturbed_starts
from ._optimise import stabilising_start as stabilising_start
from ._active_set import FaceNewton as FaceNewton
from ._barrier_newton import BarrierNewton as BarrierNewton
from ._iterate import iterative_solve as iterative_solve
from ._moerder_calise import MoerderCalise as MoerderCalise
from ._optax_solver import OptaxSolver as OptaxSolver
from ._optax_minimiser import OptaxMinimiser as OptaxMinimiser
from ._solution import RESULTS as RESULTS
from ._strategies import ActiveSet as ActiveSet
from ._strategies import MultiStart as MultiStart
from ._strategies import Polish as Polish
from ._strategies import Portfolio as Portfolio
from ._strategies import RhoContinuation as RhoContinuation
from ._robustness import closed_loop_plant_modes as closed_loop_plant_modes
from ._robustness import loop_state_space as loop_state_space
from ._robustness import margins_from_sigma as margins_from_sigma
from ._robustness import min_sigma_over_frequency as min_sigma_over_frequency
from ._robustness import return_difference_sigma as return_difference_sigma
from ._h2 import ControllerStructure as ControllerStructure
from ._h2 import H2Problem as H2Problem
from ._h2 import h2_cost as h2_cost
from ._h2 import h2_design as h2_design
from ._h2 import h2_problem as h2_problem
from ._h2 import h2_problem_from_ltr as h2_problem_from_ltr
from ._optimise import kkt_from_gradients as kkt_from_gradients
from ._plant import Plant as Plant
from ._plant import plant_from_arrays as plant_from_arrays
from ._h2 import h2_starts as h2_starts
from ._h2 import normalise_units as normalise_units
from ._solution import result_name as result_name
from . import constraints as constraints
from . import derivatives as derivatives
from . import solvers as solvers
