"""Controllers: the fast-control gain (eq. 15, 17; fixed or scheduled in q2), the slow computed-torque control (eq. 12-13), the composite full-state and output-feedback controls, the reference trajectory, the replay of recorded torques."""

from ._controllers import SIMULATION_COMPENSATOR as SIMULATION_COMPENSATOR
from ._controllers import AbstractController as AbstractController
from ._controllers import CompositeFullStateControl as CompositeFullStateControl
from ._controllers import CompositeOutputControl as CompositeOutputControl
from ._controllers import ControlSignals as ControlSignals
from ._controllers import SlowControl as SlowControl
from ._controllers import fast_design as fast_design
from ._controllers import paper_controllers as paper_controllers
from ._fast_gain import FastGain as FastGain
from ._fast_gain import fast_gain as fast_gain
from ._replay import TorqueReplay as TorqueReplay
from ._scheduled_gain import ScheduledGain as ScheduledGain
from ._scheduled_gain import switch_where_unstable as switch_where_unstable
from ._trajectory import ReferenceTrajectory as ReferenceTrajectory
from ._trajectory import reference_trajectory as reference_trajectory
