"""The README's benchmark table is the one `python -m bench.table` prints from docs/bench-results.json."""

import json
import re
from pathlib import Path

from bench.table import DEFAULT, table

ROOT = Path(__file__).resolve().parents[2]


def test_the_readme_shows_the_recorded_run():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    shown = re.search(r"<!-- bench.table -->\n(.*?)\n<!-- /bench.table -->", readme, re.S)
    assert shown, "README.md: the benchmark table's markers are missing"
    assert shown.group(1).strip() == table(json.loads(DEFAULT.read_text(encoding="utf-8"))), \
        "README.md's benchmark table differs from docs/bench-results.json: paste `python -m bench.table` into it"
