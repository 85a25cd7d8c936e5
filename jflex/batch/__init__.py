"""Batches: sharded maps and resumable chunked runs, robustness sweeps over q2, payload and stiffness, gain schedules and multi-model designs."""

from ._multimodel import BATCH_DEFAULTS as BATCH_DEFAULTS
from ._multimodel import GainSchedule as GainSchedule
from ._multimodel import MultiModelDesign as MultiModelDesign
from ._multimodel import gain_schedule as gain_schedule
from ._multimodel import multi_model_design as multi_model_design
from ._multimodel import sharded_sequential_map as sharded_sequential_map
from ._sharding import BATCH_AXIS as BATCH_AXIS
from ._sharding import batch_map as batch_map
from ._sharding import batch_size_of as batch_size_of
from ._sharding import fingerprint as fingerprint
from ._sharding import run_chunked as run_chunked
from ._sharding import stack_pytrees as stack_pytrees
from ._sweep import DEFAULT_FREQUENCIES as DEFAULT_FREQUENCIES
from ._sweep import SWEEP_CSV_COLUMNS as SWEEP_CSV_COLUMNS
from ._sweep import SweepResult as SweepResult
from ._sweep import check_grid as check_grid
from ._sweep import check_nominal_stability as check_nominal_stability
from ._sweep import nominal_designs as nominal_designs
from ._sweep import plant_modes as plant_modes
from ._sweep import q2_grid_with_zero as q2_grid_with_zero
from ._sweep import sweep as sweep
from ._sweep import sweep_parameters as sweep_parameters
