import os

import pytest

os.environ["CI"] = "true"  # rerun (SDK and CLI) honours CI: no analytics from tests


@pytest.fixture(scope="session")
def params():
    from plant_emulator.params import load_parameters

    return load_parameters()


@pytest.fixture(scope="session")
def model(params):
    from plant_emulator.model import FullCarModel

    return FullCarModel.from_params(params)
