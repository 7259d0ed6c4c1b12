"""Fixtures shared by every test folder: a seeded generator, the service tests' real server
(session), the synthetic-only bundles of the jobs tests."""

import numpy as np
import pytest

from tests.support.server import service_server  # noqa: F401  the service tests' real server (session)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def synthetic_bundles(tmp_path_factory):
    """A shipped-bundles folder whose default is the synthetic-only model (the jobs tests'
    pairs are synthetic): tests.support.jobs.export_synthetic_bundles, once per session."""
    from tests.support.jobs import export_synthetic_bundles

    return export_synthetic_bundles(tmp_path_factory.mktemp("synthetic_bundles"))
