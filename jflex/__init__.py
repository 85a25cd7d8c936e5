"""jflex: composite control of a two-link flexible arm, in JAX.

The layers, each importing only those before it: `jflex.validation` (argument
checks), `jflex.model` and `jflex.linalg` (the base), `jflex.design`,
`jflex.control` and `jflex.compleib`, `jflex.sim`, `jflex.batch`, `jflex.identification` and
`jflex.tuning`, `jflex.report`. The most used names
are re-exported here.

Reproduces and extends Siciliano, Prasad and Calise, "Design of a Composite
Controller for a Two-Link Flexible Manipulator". Importing jflex enables float64
(``jax_enable_x64``): every public function computes and returns float64, and turns on
JAX's persistent compilation cache in the user's cache directory, so that a later process loads the
programs an earlier one compiled (``JFLEX_CACHE_DIR`` moves it, ``JFLEX_CACHE_DIR=off`` turns it off;
`compilation_cache_dir` says where it is).
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from ._cache import compilation_cache_dir as compilation_cache_dir  # noqa: E402
from ._cache import configure_compilation_cache as _configure_compilation_cache  # noqa: E402

_configure_compilation_cache()  # JAX's persistent compilation cache, in the user's cache directory (jflex/_cache.py)

from . import batch as batch  # noqa: E402
from . import compleib as compleib  # noqa: E402
from . import control as control  # noqa: E402
from . import design as design  # noqa: E402
from . import identification as identification  # noqa: E402
from . import linalg as linalg  # noqa: E402
from . import model as model  # noqa: E402
from . import report as report  # noqa: E402
from . import sim as sim  # noqa: E402
from . import tuning as tuning  # noqa: E402
from . import validation as validation  # noqa: E402
from .model import paper as paper  # noqa: E402  (the printed numbers, for reference)

__version__ = "0.1.0"

from .batch import SweepResult as SweepResult  # noqa: E402
from .batch import gain_schedule as gain_schedule  # noqa: E402
from .batch import multi_model_design as multi_model_design  # noqa: E402
from .batch import sweep as sweep  # noqa: E402
from .batch import sweep_parameters as sweep_parameters  # noqa: E402
from .control import AbstractController as AbstractController  # noqa: E402
from .control import CompositeFullStateControl as CompositeFullStateControl  # noqa: E402
from .control import CompositeOutputControl as CompositeOutputControl  # noqa: E402
from .control import ControlSignals as ControlSignals  # noqa: E402
from .control import FastGain as FastGain  # noqa: E402
from .control import ReferenceTrajectory as ReferenceTrajectory  # noqa: E402
from .control import ScheduledGain as ScheduledGain  # noqa: E402
from .control import switch_where_unstable as switch_where_unstable  # noqa: E402
from .control import SlowControl as SlowControl  # noqa: E402
from .control import TorqueReplay as TorqueReplay  # noqa: E402
from .control import fast_design as fast_design  # noqa: E402
from .control import fast_gain as fast_gain  # noqa: E402
from .control import paper_controllers as paper_controllers  # noqa: E402
from .control import reference_trajectory as reference_trajectory  # noqa: E402
from .design import Design as Design  # noqa: E402
from .design import PoleBound as PoleBound  # noqa: E402
from .design import StabilityMargin as StabilityMargin  # noqa: E402
from .design import ControllerStructure as ControllerStructure  # noqa: E402
from .design import Plant as Plant  # noqa: E402
from .design import h2_design as h2_design  # noqa: E402
from .design import CompensatorStructure as CompensatorStructure  # noqa: E402
from .design import FullStateDesign as FullStateDesign  # noqa: E402
from .design import LTRProblem as LTRProblem  # noqa: E402
from .design import closed_loop_plant_modes as closed_loop_plant_modes  # noqa: E402
from .design import design_compensator as design_compensator  # noqa: E402
from .design import full_state_design as full_state_design  # noqa: E402
from .design import kkt_residual as kkt_residual  # noqa: E402
from .design import ltr_cost as ltr_cost  # noqa: E402
from .design import ltr_problem as ltr_problem  # noqa: E402
from .design import margins_from_sigma as margins_from_sigma  # noqa: E402
from .design import perturbed_starts as perturbed_starts  # noqa: E402
from .design import return_difference_sigma as return_difference_sigma  # noqa: E402
from .design import stabilising_start as stabilising_start  # noqa: E402
from .identification import IdentificationResult as IdentificationResult  # noqa: E402
from .identification import MotionData as MotionData  # noqa: E402
from .identification import PaperTargets as PaperTargets  # noqa: E402
from .identification import identify as identify  # noqa: E402
from .identification import paper_targets as paper_targets  # noqa: E402
from .linalg import is_stable as is_stable  # noqa: E402
from .linalg import lqr as lqr  # noqa: E402
from .linalg import modal_damping as modal_damping  # noqa: E402
from .linalg import riccati_residual as riccati_residual  # noqa: E402
from .linalg import solve_care as solve_care  # noqa: E402
from .linalg import solve_lyapunov as solve_lyapunov  # noqa: E402
from .linalg import spectral_abscissa as spectral_abscissa  # noqa: E402
from .model import ArmModel as ArmModel  # noqa: E402
from .model import ArmParams as ArmParams  # noqa: E402
from .model import ClampedModes as ClampedModes  # noqa: E402
from .model import DynamicsTerms as DynamicsTerms  # noqa: E402
from .model import FastSubsystem as FastSubsystem  # noqa: E402
from .model import TwoTimeScale as TwoTimeScale  # noqa: E402
from .model import accelerations as accelerations  # noqa: E402
from .model import arm_model as arm_model  # noqa: E402
from .model import clamped_modes as clamped_modes  # noqa: E402
from .model import dynamics_terms as dynamics_terms  # noqa: E402
from .model import elastic_energy as elastic_energy  # noqa: E402
from .model import energy as energy  # noqa: E402
from .model import fast_subsystem as fast_subsystem  # noqa: E402
from .model import fast_subsystem_from_primed as fast_subsystem_from_primed  # noqa: E402
from .model import joint2_position as joint2_position  # noqa: E402
from .model import mass_matrix as mass_matrix  # noqa: E402
from .model import nonlinear_forces as nonlinear_forces  # noqa: E402
from .model import paper_fast_subsystem as paper_fast_subsystem  # noqa: E402
from .model import quasi_steady_elastic_forces as quasi_steady_elastic_forces  # noqa: E402
from .model import rigid_tip_position as rigid_tip_position  # noqa: E402
from .model import tip_position as tip_position  # noqa: E402
from .model import two_time_scale as two_time_scale  # noqa: E402
from .sim import LinearisedLoop as LinearisedLoop  # noqa: E402
from .sim import Merson as Merson  # noqa: E402
from .sim import SimulationResult as SimulationResult  # noqa: E402
from .sim import linearised_loop as linearised_loop  # noqa: E402
from .sim import simulate as simulate  # noqa: E402
from .sim import simulation_metrics as simulation_metrics  # noqa: E402
from .tuning import Scenario as Scenario  # noqa: E402
from .tuning import TuningResult as TuningResult  # noqa: E402
from .tuning import tune as tune  # noqa: E402
