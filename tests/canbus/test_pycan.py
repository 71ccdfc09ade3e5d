"""`import mr_hil.cli` makes python-can load without asammdf (0.45 s of a controller's start), and
python-can's own MF4 writer and reader still work when first made: each case runs in a fresh
interpreter, since the point is what happens at the first `import can`."""

import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("asammdf")

WRITE_AND_READ = """
import sys
import mr_hil.cli  # the command line's set-up: python-can without asammdf
import can
assert "asammdf" not in sys.modules, "python-can imported asammdf"
frames = [can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), is_extended_id=False, timestamp=i * 0.001)
          for i in range(20)]
with can.Logger(sys.argv[1]) as log:  # python-can's own MF4Writer, from its table of writers
    for m in frames:
        log.on_message_received(m)
assert "asammdf" in sys.modules
back = list(can.LogReader(sys.argv[1]))
assert [(m.arbitration_id, bytes(m.data)) for m in back] == [(m.arbitration_id, bytes(m.data)) for m in frames], back
print("ok", len(back))
"""


def run(code: str, *args: str) -> str:
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_can_loads_without_asammdf_and_mf4_logs_still_work(tmp_path):
    assert run(WRITE_AND_READ, str(tmp_path / "bus.mf4")).split() == ["ok", "20"]


def test_the_block_writer_completes_python_cans_mf4_module(tmp_path):
    out = run("""
        import sys
        import mr_hil.cli
        import can
        from mr_hil.canbus.mf4 import BlockMF4Writer
        assert "asammdf" not in sys.modules
        log = BlockMF4Writer(sys.argv[1], block=4)
        for i in range(10):
            log.on_message_received(can.Message(arbitration_id=0x200, data=bytes([i]), is_extended_id=False,
                                                timestamp=i * 0.01))
        log.stop()
        print(len(list(can.LogReader(sys.argv[1]))))
    """, str(tmp_path / "b.mf4"))
    assert out.split() == ["10"]


def test_nothing_is_deferred_when_asammdf_came_first():
    out = run("""
        import sys
        import asammdf
        import mr_hil.cli
        import can
        import can.io.mf4 as mf4
        print(mf4.asammdf is asammdf, any(type(f).__name__ == "_Finder" for f in sys.meta_path))
    """)
    assert out.split() == ["True", "False"]
