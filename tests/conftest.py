import pytest

from sitl.config import load_vehicle_config


@pytest.fixture(scope="session")
def cfg():
    return load_vehicle_config()
