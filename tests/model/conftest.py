import pytest


@pytest.fixture(autouse=True, scope="module")
def _model_tests_on_one_thread(one_thread):
    """Every model test runs on one torch thread (tests/conftest.py)."""
