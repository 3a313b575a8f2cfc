import pytest

from sitl.config import load_vehicle_config
from tests.browser import chromium  # noqa: F401 - a fixture: Debian's chromium, installed when missing


@pytest.fixture(scope="session")
def cfg():
    return load_vehicle_config()
