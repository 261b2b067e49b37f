"""Shared fixtures. Environment for fast, deterministic numerics is set before numpy loads."""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def params():
    from rada_model.parameter_sets import parameter_set
    return parameter_set("table-4.5")


@pytest.fixture(scope="session")
def artifacts(tmp_path_factory):
    """Directory for test artefacts (screenshots) kept after the run: test-artifacts/."""
    from pathlib import Path
    d = Path(__file__).resolve().parent.parent / "test-artifacts"
    d.mkdir(exist_ok=True)
    return d
