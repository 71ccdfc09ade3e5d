"""The kernels compiled ahead of time (jit/aot.py): the JIT's results bit for bit, never stale, no numba.

The module is built once per source version into the test cache (about 30 s the first time, like
the JIT's own first compile), then each check runs in a fresh process: with the module (the
default), with MR_HIL_AOT=0 (the JIT), or with NUMBA_DISABLE_JIT=1 (Python).
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mr_hil import jit
from mr_hil.jit import aot

REPO = Path(jit.__file__).resolve().parents[2]

# What every mode computes: fingerprints of offline runs (plant alone, passive and MR), of closed
# loops (three laws, one with the DBC's quantization), of a law alone over random inputs, of the
# derived columns and the Wk-weighted metrics; and which heavy modules the process imported.
PROBE = r"""
import hashlib, json, sys
import numpy as np
from mr_hil import jit
from mr_hil.controller.config import load_calibration
from mr_hil.controller.laws import make_law
from mr_hil.offline.closed_loop import run_law
from mr_hil.plant.params import load_parameters
from mr_hil.plant.roads import make_road
from mr_hil.plant.simulate import simulate

DURATION = float(sys.argv[1])
p, cal = load_parameters(), load_calibration()
out = {}
for damper, v in (("passive", 0.0), ("mr", 0.76)):
    run = simulate(p, make_road("bump2"), damper=damper, voltage_v=v, duration_s=DURATION)
    out[damper] = run.fingerprint()
    cols = run.columns(0)
    raw = b"".join(np.ascontiguousarray(c).tobytes() for c in cols.values())
    out[damper + "-columns"] = hashlib.sha256(raw).hexdigest()
    out[damper + "-metrics"] = repr(sorted(run.metrics(0).items()))
contract = None
if len(sys.argv) > 2:
    from mr_hil.dbc.contract import Contract
    contract = Contract()
for law in ("fuzzy", "skyhook", "pid"):
    out[law] = run_law(p, make_road("bump1"), law, cal, duration_s=DURATION)[0].fingerprint()
quantized = run_law(p, make_road("bump1"), "fuzzy", cal, duration_s=DURATION, contract=contract)[0]
out["fuzzy-quantized"] = quantized.fingerprint()
law, volts = make_law("sh-add", cal), np.zeros(4)
rng, h = np.random.default_rng(1), hashlib.sha256()
for _ in range(200):
    law.update_corners(0.002, rng.normal(size=(4, 4)), volts)
    h.update(volts.tobytes())
out["law"] = h.hexdigest()
out["aot"] = jit.AOT is not None
out["heavy"] = sorted({m.split(".")[0] for m in sys.modules} & {"numba", "llvmlite", "scipy"})
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def built():
    """The module of the current source, in the tests' cache (built here when it is not there)."""
    if jit.AOT is None and not jit.AOT_PATH.is_file():
        aot.build(log=lambda *a: None)
    assert jit.AOT_PATH.is_file()
    return jit.AOT_PATH


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("MR_HIL_AOT", "NUMBA_DISABLE_JIT")}
    env.update({"MR_HIL_CACHE_DIR": str(jit.cache_root()), "PYTHONPATH": str(REPO), **extra})
    return env


def _probe(duration_s: float, *extra_args: str, **env) -> dict:
    done = subprocess.run([sys.executable, "-c", PROBE, str(duration_s), *extra_args], capture_output=True, text=True,
                          env=_env(**env), timeout=600)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1])


def test_the_module_gives_the_jits_results_bit_for_bit_without_numba_or_scipy(built):
    with_aot = _probe(2.0, "quantized")
    with_jit = _probe(2.0, "quantized", MR_HIL_AOT="0")
    assert with_aot.pop("aot") and not with_jit.pop("aot")
    assert with_aot.pop("heavy") == [], "the start with the module imports neither numba nor scipy"
    assert "numba" in with_jit.pop("heavy")
    assert with_aot == with_jit


def test_without_jit_everything_still_runs_as_python(built):
    """NUMBA_DISABLE_JIT=1: the module is not loaded and the same functions run as Python (the same
    numbers: IEEE arithmetic in the same order, no fastmath)."""
    python = _probe(0.05, NUMBA_DISABLE_JIT="1")
    compiled = _probe(0.05)
    assert not python.pop("aot") and compiled.pop("aot")
    python.pop("heavy"), compiled.pop("heavy")
    assert python == compiled


@pytest.mark.parametrize("law", [[], ["--law", "fuzzy"]], ids=["plant", "law"])
def test_plant_emulator_starts_without_numba_scipy_or_pandas(built, tmp_path, law):
    """The hot start, whole: `plant-emulator --road bump1` (and under a law) writes its CSV and
    summary without them (nor cantools, which imports python-can, which imports asammdf and pandas)."""
    heavy = {"numba", "llvmlite", "scipy", "pandas", "cantools"}
    code = (f"import sys; from mr_hil.cli.plant_emulator import main; main(['--road', 'bump1', '--out', 'r', *{law}]); "
            f"print(sorted({{m.split('.')[0] for m in sys.modules}} & {heavy}))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                          env=_env())
    assert done.returncode == 0, done.stderr
    assert done.stdout.splitlines()[-1] == "[]"
    assert (tmp_path / "r" / "timeseries.csv").stat().st_size > 0


def _starts(tmp_path: Path, cache_root: Path) -> dict:
    code = "import json, sys; from mr_hil import jit; print(json.dumps([jit.AOT is not None, 'numba' in sys.modules]))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                          env=_env(MR_HIL_CACHE_DIR=str(cache_root), PYTHONPATH=str(tmp_path)))
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_a_module_built_for_another_source_is_never_loaded(built, tmp_path):
    """A copy of the package finds the module; an edit of a kernel (a new key) does not, and runs the JIT."""
    shutil.copytree(REPO / "mr_hil", tmp_path / "mr_hil", ignore=shutil.ignore_patterns("__pycache__"))
    assert _starts(tmp_path, jit.cache_root()) == [True, False]
    kernel = tmp_path / "mr_hil" / "plant" / "kernel.py"
    kernel.write_text(kernel.read_text(encoding="utf-8") + "\n# an edit\n", encoding="utf-8")
    assert _starts(tmp_path, jit.cache_root()) == [False, True]


def test_a_module_under_another_key_folder_is_not_used(built, tmp_path):
    """Staleness is the folder: the same file in another source version's folder is not found."""
    stale = tmp_path / "numba-0123456789abcdef" / built.name
    stale.parent.mkdir()
    shutil.copy(built, stale)
    assert _starts(REPO, tmp_path) == [False, True]
    assert aot.clear(tmp_path) == [stale] and not stale.exists()


CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 167
model name\t: Intel(R) Xeon(R) Processor
cpu MHz\t\t: 2600.000
flags\t\t: fpu sse sse2 avx avx2 fma

processor\t: 1
vendor_id\t: GenuineIntel
flags\t\t: fpu sse sse2
"""


def test_the_cpu_key_names_the_model_and_its_features_and_nothing_else():
    key = jit.cpu_key(CPUINFO)
    assert key.startswith("cpu-") and key == jit.cpu_key(CPUINFO.replace("2600.000", "1200.512"))  # the clock
    assert key == jit.cpu_key(CPUINFO.replace("avx avx2", "avx2 avx"))  # the features as a set
    assert key == jit.cpu_key(CPUINFO.split("\n\n")[0])  # the first processor only
    for other in (CPUINFO.replace(" avx2", ""), CPUINFO.replace("167", "85"), CPUINFO.replace("Intel(R)", "AMD")):
        assert jit.cpu_key(other) != key
    assert jit.cpu_key("") == "generic" and jit.cpu_key("cpu MHz : 1.0\n") == "generic"
    assert jit.CPU_KEY in jit.AOT_PATH.name and jit.AOT_PATH.parent == jit.CACHE_DIR


def test_a_module_built_for_another_cpu_is_never_loaded(built, tmp_path):
    """The module is for this CPU's instructions: under another CPU's key (the same source) it is not found."""
    other = tmp_path / jit.CACHE_DIR.name / jit.aot_path(jit.CACHE_DIR, jit.cpu_key(CPUINFO)).name
    other.parent.mkdir()
    shutil.copy(built, other)
    assert other.name != built.name
    assert _starts(REPO, tmp_path) == [False, True]
    shutil.copy(built, other.parent / built.name)
    assert _starts(REPO, tmp_path) == [True, False]


def _has_avx2() -> bool:
    cpuinfo = Path("/proc/cpuinfo")
    return cpuinfo.exists() and " avx2" in cpuinfo.read_text(encoding="utf-8", errors="replace")


@pytest.mark.skipif(shutil.which("objdump") is None or not _has_avx2(), reason="needs objdump and a CPU with AVX2")
def test_the_module_uses_this_cpus_vector_instructions(built):
    """Built for the CPU's model and features (as the JIT's code), not pycc's generic x86-64: the
    batch's lane loops are AVX2 (ymm registers), which the generic target never emits."""
    done = subprocess.run(["objdump", "-d", "--no-show-raw-insn", str(built)], capture_output=True, text=True,
                          timeout=120, check=True)
    assert "%ymm" in done.stdout


def test_every_kernel_that_python_calls_is_annotated_and_exported():
    entries = aot.exports()
    names = {name for name, _, _ in entries}
    for fn, options in jit.KERNELS:
        if options.get("inline") != "always":
            assert jit.symbol(fn) in names, f"{fn.__module__}.{fn.__name__} is not exported"
    assert {"plant_kernel__step", "plant_kernel__advance", "controller_law_kernel__update",
            "offline_loop_kernel__closed_loop", "plant_wk_kernel__sos_filter", "plant_kernel__hold_voltage",
            "offline_loop_kernel__quantize"} <= names
    signatures = {n: s for n, _, s in entries}
    assert signatures["plant_wk_kernel__sos_filter"] == "none(f8[:, ::1], f8[:, ::1], f8[:, ::1])"
    assert signatures["offline_loop_kernel__quantize"] == "f8(f8[::1], f8)"


def test_without_a_c_compiler_the_build_says_so_and_the_jit_serves(tmp_path):
    done = subprocess.run([sys.executable, "-m", "mr_hil.cli.kernels", "--build"], capture_output=True, text=True,
                          timeout=300, env=_env(MR_HIL_CACHE_DIR=str(tmp_path), CC="/bin/false"))
    assert done.returncode == 1, done.stderr
    said = done.stderr.strip().splitlines()
    assert len(said) == 1 and "needs a C compiler" in said[0] and "the JIT keeps serving" in said[0], said
    assert not list(tmp_path.glob("numba-*/mr_hil_aot*")) and not list(tmp_path.glob("numba-*/aot-*"))


def test_a_kernel_without_annotations_is_refused_by_the_build(monkeypatch):
    def unannotated(S, k):
        return k

    monkeypatch.setattr(jit, "KERNELS", [*jit.KERNELS, (unannotated, dict(jit.OPTIONS))])
    monkeypatch.setattr(aot, "KERNELS", jit.KERNELS)
    with pytest.raises(aot.BuildError, match="unannotated"):
        aot.exports()

    def fast(S: jit.F1) -> None:
        pass

    monkeypatch.setattr(jit, "KERNELS", [*jit.KERNELS, (fast, {**jit.OPTIONS, "fastmath": True})])
    monkeypatch.setattr(aot, "KERNELS", jit.KERNELS)
    with pytest.raises(aot.BuildError, match="fastmath"):
        aot.exports()

    def half(S: jit.F1, k):
        return k

    with pytest.raises(ValueError, match="no type annotation on k, return"):
        jit.argument_types(half)


def _python_function(name: str):
    return next(fn for fn, _ in jit.KERNELS if fn.__name__ == name and fn.__module__ == "mr_hil.plant.kernel")


def test_the_argument_check_refuses_what_the_compiled_code_cannot_take():
    """numba's unboxing checks an array's element size only: the check stands before every call."""
    calls = []
    start = jit.checked(_python_function("start"), lambda *a: calls.append(a))
    S, roads, cur, zr0 = np.zeros(47), np.zeros((3, 5)), np.zeros(2, dtype=np.int64), np.zeros(4)
    start(S, roads, 0.0, cur, zr0)
    start(S, roads, 0, cur, zr0)  # an int where a float goes: converted exactly, as numba would
    assert len(calls) == 2
    for wrong, message in (((S, roads.ravel(), 0.0, cur, zr0), "roads is float64, 1-D"),
                           ((S, roads, 0.0, cur.astype(float), zr0), "cur is float64"),
                           ((S, roads, 0.0, cur, np.zeros(8)[::2]), "zr0 is float64, 1-D, strided"),
                           ((S, roads, "0", cur, zr0), "t is str"),
                           ((list(S), roads, 0.0, cur, zr0), "S is list")):
        with pytest.raises(TypeError, match=message):
            start(*wrong)
    assert len(calls) == 2
