"""Shared test set-up: float64 on, and fixtures built once per session."""

import jax

jax.config.update("jax_enable_x64", True)

import contextlib
import logging

import numpy as np
import pytest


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
