"""Tuning the composite controller's fast part through the simulation of the nonlinear sampled-data loop (`tune`), the manoeuvres it is tuned on (`Scenario`)."""

from ._scenario import Scenario as Scenario
from ._tune import OBJECTIVES as OBJECTIVES
from ._tune import OPTIMISERS as OPTIMISERS
from ._tune import CostSettings as CostSettings
from ._tune import TuningProblem as TuningProblem
from ._tune import TuningResult as TuningResult
from ._tune import evaluate_scenarios as evaluate_scenarios
from ._tune import ltr_controller as ltr_controller
from ._tune import objective_value_and_grad as objective_value_and_grad
from ._tune import path_decay_rates as path_decay_rates
from ._tune import scenario_cost as scenario_cost
from ._tune import tune as tune
from ._tune import tuning_problem as tuning_problem
