"""Identification of the arm's physical parameters from data: measured motion (output error through the simulation) or the paper's printed numbers."""

from ._data import CSV_COLUMNS as CSV_COLUMNS
from ._data import PAPER_GROUPS as PAPER_GROUPS
from ._data import MotionData as MotionData
from ._data import PaperTargets as PaperTargets
from ._data import half_unit_last_digit as half_unit_last_digit
from ._data import paper_target_values as paper_target_values
from ._data import paper_targets as paper_targets
from ._data import simulated_motion as simulated_motion
from ._identify import FIELDS as FIELDS
from ._identify import MAX_LOG_ERROR as MAX_LOG_ERROR
from ._identify import MOTION_COLUMNS as MOTION_COLUMNS
from ._identify import IdentificationResult as IdentificationResult
from ._identify import identify as identify
