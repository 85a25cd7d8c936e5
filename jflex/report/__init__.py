"""Output: CSV/JSON files, every figure, the reproduction report (report.json, report.md) and the command line (`jflex reproduce`, `jflex sweep`)."""

from ._cli import main as main
from ._design_report import BOUNDED_POLE_MAGNITUDE as BOUNDED_POLE_MAGNITUDE
from ._design_report import CANONICAL as CANONICAL
from ._design_report import compensator_entry as compensator_entry
from ._design_report import paper_fast_design_section as paper_fast_design_section
from ._design_report import write_fig2 as write_fig2
from ._io import to_jsonable as to_jsonable
from ._io import write_csv as write_csv
from ._model_report import design_markdown as design_markdown
from ._model_report import model_markdown as model_markdown
from ._model_report import model_section as model_section
from ._model_report import write_report as write_report
from ._sim_report import CONTROLLERS as CONTROLLERS
from ._sim_report import default_designs as default_designs
from ._sim_report import path_stability as path_stability
from ._sim_report import run_controller as run_controller
from ._sim_report import simulation_markdown as simulation_markdown
from ._sim_report import simulation_section as simulation_section
from ._sim_report import write_figures as write_figures
from ._sweep_report import plot_gain_schedule as plot_gain_schedule
from ._sweep_report import plot_sweep as plot_sweep
from ._sweep_report import read_sweep_csv as read_sweep_csv
from ._sweep_report import summarise_sweep as summarise_sweep
from ._sweep_report import sweep_command as sweep_command
from ._sweep_report import write_sweep_csv as write_sweep_csv
