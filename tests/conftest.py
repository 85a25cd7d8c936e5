"""Shared test set-up: float64 on, and fixtures built once per session."""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np
import pytest


@pytest.fixture(scope="session")
def rng():
    return np.random.default_rng(20261213)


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
