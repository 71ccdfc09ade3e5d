"""The merge's row order without pyarrow.compute (mr_hil.sweep.store.take): the table Table.take
gives, nulls, text and lists included, and a merge imports neither pyarrow.compute nor pandas."""

import subprocess
import sys

import pyarrow as pa

from mr_hil.sweep.store import take


def test_take_is_table_take():
    table = pa.table({
        "text": pa.array(["a", None, "ccc", "", "dd"]),
        "number": pa.array([1.5, None, -0.0, float("nan"), 2.0]),
        "whole": pa.array([None, 3, 4, None, 6], type=pa.int64()),
        "dense": pa.array([0.1, 0.2, 0.3, 0.4, 0.5]),
        "corners": pa.array([[1.0, 2.0], None, [3.0], [], [4.0, 5.0, 6.0]]),
    })
    for rows in ([4, 0, 2, 1, 3], [1, 1, 3], [2]):
        ours, ref = take(table, rows), table.take(rows)
        assert_same(take(table, rows), table.take(rows))
    sliced = pa.concat_tables([table.slice(1, 3), table.slice(0, 2)])  # offsets and chunks
    assert_same(take(sliced, [4, 0, 2]), sliced.take([4, 0, 2]))


def assert_same(ours, ref):
    assert ours.schema == ref.schema and ours.num_rows == ref.num_rows
    for a, b in zip(ours.to_pylist(), ref.to_pylist()):
        assert list(a) == list(b)
        assert all(x == y or (x != x and y != y) for x, y in zip(a.values(), b.values())), (a, b)


def test_a_merge_imports_no_pyarrow_compute(tmp_path):
    """Nor the summary (its columns are float64 already: no cast)."""
    code = f"""
import sys
from mr_hil.cli import hil_sweep
open({str(tmp_path / 's.toml')!r}, 'w').write('[sweep]\\nname = "m"\\nlaws = ["pid"]\\nroads = ["bump1", "bump2"]\\nduration_s = 0.2\\n')
code = hil_sweep.main([{str(tmp_path / 's.toml')!r}, '--out', {str(tmp_path / 'o')!r}, '--quiet', '--no-figures', '--chunk', '1'])
print(code, 'pyarrow.compute' in sys.modules, 'pandas' in sys.modules)
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.stdout.split()[-3:] == ["0", "False", "False"], done.stdout + done.stderr
