import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def random_hand(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Hand-sized random 3D points, (21, 3) or (n, 21, 3) mm, wrist at the origin."""
    shape = (21, 3) if n is None else (n, 21, 3)
    pts = rng.normal(scale=40.0, size=shape)
    pts[..., 0, :] = 0.0
    return pts


from service_harness import service_server  # noqa: E402,F401  the service tests' real server (session)


@pytest.fixture(scope="session")
def synthetic_bundles(tmp_path_factory):
    """A shipped-bundles folder whose default is the synthetic-only model (the jobs tests'
    pairs are synthetic): tests.jobs_helpers.export_synthetic_bundles, once per session."""
    from tests.jobs_helpers import export_synthetic_bundles

    return export_synthetic_bundles(tmp_path_factory.mktemp("synthetic_bundles"))
