"""The guide's benchmark table is the one `python -m bench.table` prints from docs/bench-results.json."""

import json
import re
from pathlib import Path

from bench.table import DEFAULT, table

ROOT = Path(__file__).resolve().parents[2]


def test_the_readme_shows_the_recorded_run():
    readme = (ROOT / "docs" / "guide" / "benchmarks.md").read_text(encoding="utf-8")
    shown = re.search(r"<!-- bench.table -->\n(.*?)\n<!-- /bench.table -->", readme, re.S)
    assert shown, "docs/guide/benchmarks.md: the benchmark table's markers are missing"
    assert shown.group(1).strip() == table(json.loads(DEFAULT.read_text(encoding="utf-8"))), \
        "docs/guide/benchmarks.md's table differs from docs/bench-results.json: paste `python -m bench.table` into it"
