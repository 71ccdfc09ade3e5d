"""`python -m bench.table [FILE]`: a bench-results JSON (make bench) as the guide's Markdown table
(docs/guide/benchmarks.md), so its figures are the figures of one recorded run, never typed by hand."""

from __future__ import annotations

import json
import sys
from pathlib import Path

DEFAULT = Path(__file__).resolve().parent.parent / "docs" / "bench-results.json"


def fmt(v) -> str:
    """A figure as the tables show it: 3 significant digits, thousands separated."""
    return "-" if v is None else f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"


def table(result: dict) -> str:
    lines = ["| benchmark | value | baseline | ratio | target |", "|---|---|---|---|---|"]
    for r in result["rows"]:
        baseline = "" if r["baseline"] is None else f"{fmt(r['baseline'])} {r['baseline_unit']}"
        ratio = "" if r["ratio"] is None else fmt(r["ratio"])
        note = f" ({r['note']})" if r["note"] else ""
        lines.append(f"| {r['name']} | {fmt(r['value'])} {r['unit']}{note} | {baseline} | {ratio} | "
                     f"{r['target']} {'✔' if r['met'] else '✘'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    path = Path(args[0]) if args else DEFAULT
    result = json.loads(path.read_text(encoding="utf-8"))
    print(f"{'quick run, ' if result['quick'] else ''}{result['date']}, Python {result['python']}, "
          f"{result['cpus']} CPUs, {result['seconds']:.0f} s\n")
    print(table(result))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
