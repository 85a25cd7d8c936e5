"""Simulation of the nonlinear arm under sampled-data control, the Runge-Kutta-Merson solver, the loop linearised along a path, the metrics."""

from ._merson import Merson as Merson
from ._simulate import SOLVERS as SOLVERS
from ._simulate import LinearisedLoop as LinearisedLoop
from ._simulate import SimulationResult as SimulationResult
from ._simulate import linearised_loop as linearised_loop
from ._simulate import loop_matrices as loop_matrices
from ._simulate import simulate as simulate
from ._simulate import simulation_metrics as simulation_metrics
