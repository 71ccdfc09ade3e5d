import os

import pytest

os.environ.setdefault("RERUN", "off")  # no viewer, no analytics from tests
os.environ.setdefault("CI", "true")


@pytest.fixture(scope="session")
def params():
    from plant_emulator.params import load_parameters

    return load_parameters()


@pytest.fixture(scope="session")
def model(params):
    from plant_emulator.model import FullCarModel

    return FullCarModel.from_params(params)
