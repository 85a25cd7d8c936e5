"""Shared test set-up: float64 on, the legacy XLA CPU runtime, and fixtures built once per session."""

from jflex._runtime import use_legacy_cpu_runtime

# Before any JAX computation: see jflex/_runtime.py (the thunk runtime is ~20x slower on the
# optimiser's Newton step inside loops and deadlocks on its vmapped form with one intra-op thread).
use_legacy_cpu_runtime()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402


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
