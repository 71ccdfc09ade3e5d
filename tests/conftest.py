import os
import signal
import sys

import pytest

os.environ["CI"] = "true"  # rerun (SDK and CLI) honours CI: no analytics from tests

# A test run started in the background by a script (`make test &`, nohup) inherits SIGINT ignored,
# and so would every process the tests start (Python keeps an ignored SIGINT): the tests of Ctrl-C
# need it delivered. A handled signal is reset to its default in the processes started from here.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def params():
    from mr_hil.plant.params import load_parameters

    return load_parameters()


@pytest.fixture(scope="session")
def model(params):
    from mr_hil.plant.model import FullCarModel

    return FullCarModel.from_params(params)


@pytest.fixture
def bench(tmp_path):
    """The real processes on a free port of the host-local bus, killed when the test ends."""
    from harness import Bench

    b = Bench(tmp_path)
    yield b
    b.kill_all()


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile (or load) every kernel once before any test starts processes that need them."""
    from mr_hil import jit
    from mr_hil.controller import laws
    from mr_hil.offline import closed_loop
    from mr_hil.plant import simulate

    jit.warm(lambda: (simulate.warm(), laws.warm(), closed_loop.warm()), "tests")
    # The processes the tests start load these, even those given an empty HOME (no python-can
    # configuration, no rerun settings), which would otherwise compile everything again (30 s each)
    os.environ["MR_HIL_CACHE_DIR"] = str(jit.CACHE_DIR.parent)


def pytest_addoption(parser):
    parser.addoption("--regen-replay", action="store_true",
                     help="record a new lockstep run and rewrite the process-replay references (tests/node/replay/)")


# A pythonfmu FMU run in this process (tests/fmi, tests/controller/test_fmu_law.py: FMPy loads its
# library, which embeds this interpreter) leaves it to crash at exit in scipy's libgfortran finalizer,
# after every result is written (pythonfmu 0.7; exit status 139 instead of the suite's own). Once the
# results are out, the suite ends without running the interpreter's finalizers.
_EXIT = {}


def pytest_sessionfinish(session, exitstatus):
    _EXIT["status"] = int(exitstatus)


@pytest.hookimpl(trylast=True)
def pytest_unconfigure(config):
    if "status" in _EXIT and any(name.split(".")[0] == "pythonfmu" for name in list(sys.modules)):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_EXIT["status"])
