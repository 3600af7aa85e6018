"""Shared pytest set-up.

Experiment tests run at a quick size by default (CI); ``pytest --full`` runs them at the
paper's sizes. The ``slow`` marker (registered in pyproject.toml) tags runs of seconds to
minutes; ``-m "not slow"`` leaves them out.
"""
import pytest


def pytest_addoption(parser):
    parser.addoption("--full", action="store_true", default=False,
                     help="run experiment tests at full (paper) size")


@pytest.fixture
def full_size(request) -> bool:
    return bool(request.config.getoption("--full"))
