"""Shared test set-up: float64 on, one compilation cache for the run, and fixtures built once per session."""

import os
import shutil
import tempfile

import jax

jax.config.update("jax_enable_x64", True)

#: One persistent compilation cache for the whole run: the controller makes it before the xdist workers start,
#: the workers and the subprocesses of the smoke tests (``python -m jflex``) inherit it through the environment,
#: so that a program one process compiled is loaded, not compiled again, by the others. A cache key is the
#: program, the jax version and the flags, so a hit is the same executable. Removed at the end of the run;
#: a directory the user set is kept.
_CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
_OWN_CACHE = _CACHE_ENV not in os.environ and "PYTEST_XDIST_WORKER" not in os.environ
if _OWN_CACHE:
    os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="jflex-jax-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_ENV])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def pytest_unconfigure(config):
    if _OWN_CACHE:
        shutil.rmtree(os.environ[_CACHE_ENV], ignore_errors=True)


import contextlib
import logging

import numpy as np
import pytest


#: Test modules that share an expensive session fixture run in one xdist worker (the suite runs on two,
#: ``-n 2 --dist loadgroup`` in pyproject.toml): the default designs, the paper_mu simulations. Every
#: other module is a group of its own, so that its module-scoped fixtures are built once.
SHARED_WORKER = {
    "test_pins_design": "default_designs",
    "test_active_set": "default_designs",
    "test_pins_simulation": "paper_mu_runs",
    "test_simulate": "paper_mu_runs",
}


#: The groups that take longest (minutes of CPU each), started first: xdist hands the groups to the two workers in
#: collection order, so the long ones at the front keep the last minutes from running on one worker alone.
LONGEST_FIRST = ("default_designs", "paper_mu_runs", "test_reproduce_smoke", "test_sweep", "test_ltr_derivatives",
                 "test_optimise", "test_h2", "test_readme", "test_tuning", "test_identification", "test_multimodel")


def pytest_collection_modifyitems(config, items):
    def group(item):
        module = item.module.__name__.rsplit(".", 1)[-1]
        return SHARED_WORKER.get(module, module)

    rank = {g: i for i, g in enumerate(LONGEST_FIRST)}
    order = {id(item): i for i, item in enumerate(items)}
    items.sort(key=lambda item: (rank.get(group(item), len(rank)), order[id(item)]))
    for item in items:
        item.add_marker(pytest.mark.xdist_group(group(item)))


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(20261213)


@pytest.fixture(scope="session")
def paper_problem():
    """The paper's LTR problem (2, 2) at rho = 1e-6 (test_compensator.paper_problem_and_start)."""
    from test_compensator import paper_problem_and_start

    return paper_problem_and_start((2, 2))[0]


@pytest.fixture(scope="session")
def start():
    """The stabilising start of `paper_problem`."""
    from test_compensator import paper_problem_and_start

    return paper_problem_and_start((2, 2))[1]


#: The bandwidth bound and the margin of `jflex reproduce`'s bounded designs (jflex/_design_report.py:
#: BOUNDED_POLE_MAGNITUDE, CANONICAL): all closed-loop poles within |lambda| <= 1000 rad per unit tau,
#: spectral abscissa <= -0.01, rho = 1e-6 (the paper's).
REPRODUCE_BOUND = 1000.0
REPRODUCE_MARGIN = 0.01
REPRODUCE_RHO = 1e-6


class _DefaultDesigns:
    """``designs[obs_indices, max_pole_magnitude]``: the default `jflex.design_compensator` call on the
    paper problem (printed matrices, rho = 1e-6, margin 0.01), computed on first use, once per session.

    The default call (no G0: `stabilising_start` with abscissa -0.05, five starts, the portfolio, the
    polish, and with a bound the active-set phase) is the call `jflex reproduce` makes (it passes the
    same start and the same options explicitly). Each design takes 45-120 s on 2 cores: every test
    that needs one reads it from here.
    """

    def __init__(self):
        self._problems, self._designs = {}, {}

    def problem(self, obs_indices):
        import jflex

        obs_indices = tuple(obs_indices)
        if obs_indices not in self._problems:
            s = jflex.paper_fast_subsystem()
            K = jflex.full_state_design(s).K
            self._problems[obs_indices] = jflex.ltr_problem(s.A, s.B, s.C, K, obs_indices, REPRODUCE_RHO)
        return self._problems[obs_indices]

    def __getitem__(self, key):
        import jflex

        obs_indices, bound = tuple(key[0]), key[1]
        if (obs_indices, bound) not in self._designs:
            self._designs[obs_indices, bound] = jflex.design_compensator(
                self.problem(obs_indices), margin=REPRODUCE_MARGIN, max_pole_magnitude=bound)
        return self._designs[obs_indices, bound]


@pytest.fixture(scope="session")
def default_designs():
    """The shared default designs of the paper problem (see `_DefaultDesigns`)."""
    return _DefaultDesigns()


@pytest.fixture(scope="session")
def stated_params():
    """The case-study arm with the stated data (EI = 1 N m^2)."""
    import jflex

    return jflex.ArmParams()


@pytest.fixture(scope="session")
def stated_model(stated_params):
    import jflex

    return jflex.arm_model(stated_params)


@pytest.fixture(scope="session")
def paper_mu_params():
    """The case-study arm stiffened so that mu = 0.0503 (the paper's value)."""
    import jflex

    return jflex.ArmParams.paper_mu()


@pytest.fixture(scope="session")
def paper_mu_model(paper_mu_params):
    import jflex

    return jflex.arm_model(paper_mu_params)


class _CompileCounter(logging.Handler):
    def __init__(self):
        super().__init__()
        self.compiled = []

    def emit(self, record):
        message = record.getMessage()
        if message.startswith("Compiling "):
            self.compiled.append(message[:120])


@pytest.fixture
def count_compiles():
    """A context manager: ``with count_compiles() as compiled:`` lists the XLA compilations inside it.

    It reads JAX's own log of compilations (``jax.log_compiles``): one
    "Compiling <name> ..." record per executable built.
    """

    @contextlib.contextmanager
    def counting():
        handler = _CompileCounter()
        logger = logging.getLogger("jax")
        logger.addHandler(handler)
        try:
            with jax.log_compiles(True):
                yield handler.compiled
        finally:
            logger.removeHandler(handler)

    return counting


# --------------------------------------------------------------------------- the simulations of `jflex reproduce`


@pytest.fixture(scope="session")
def reproduce_fast_design(paper_mu_model):
    """The "model" fast design of `jflex reproduce`'s simulation section (jflex/_sim_report.py,
    ``default_designs(quick=False)``): the LQR and the LTR compensator (`jflex.fast_design`'s options,
    obs_indices (1, 3), rho 1e-2, all poles within 1000; budget 400 / 40) on the model's own fast
    subsystem at q2 = 0 (the same for both arms in the tau scale)."""
    import jflex

    return jflex.fast_design(jflex.fast_subsystem(paper_mu_model, 0.0), max_iterations=400,
                             max_inner=40)


@pytest.fixture(scope="session")
def paper_mu_controllers(paper_mu_model, reproduce_fast_design):
    """`jflex.paper_controllers` on the paper_mu arm with `reproduce_fast_design` and the paper's manoeuvre."""
    import jflex

    return jflex.paper_controllers(paper_mu_model, design=reproduce_fast_design, reference=jflex.ReferenceTrajectory())


@pytest.fixture(scope="session")
def paper_mu_runs(paper_mu_model, paper_mu_controllers):
    """{name: (result, metrics)}: the paper's manoeuvre, 8 s, default solver (Merson), 1 ms, for the three
    controllers, with the metrics as `jflex reproduce` computes them (T = 4 s, the rigid tip at q_d(T))."""
    import jflex

    reference = jflex.ReferenceTrajectory()
    target = np.asarray(jflex.rigid_tip_position(paper_mu_model, reference.qf))
    out = {}
    for name, ctrl in paper_mu_controllers.items():
        result = jflex.simulate(paper_mu_model, ctrl, t_final=8.0)
        out[name] = (result, jflex.simulation_metrics(result, manoeuvre_time=float(reference.duration), target=target))
    return out


@pytest.fixture(scope="session")
def paper_mu_loops(paper_mu_model, paper_mu_controllers):
    """{name: `jflex.linearised_loop`} at rest at q_d(T), sampled at 1 ms, for the three controllers."""
    import jflex

    return {name: jflex.linearised_loop(paper_mu_model, ctrl) for name, ctrl in paper_mu_controllers.items()}
