"""`python -m mr_hil.cli.screenshots` (make screenshots): the guide's pictures of the rerun viewer (docs/viewer/)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from mr_hil.cli.options import Parser
from mr_hil.recording.screenshots import SHOTS, ScreenshotError, record, screenshot


def build_parser() -> Parser:
    ap = Parser(prog="python -m mr_hil.cli.screenshots",
                description="Pictures of the rerun viewer from fresh lockstep runs (make screenshots).")
    ap.add_argument("--out", type=Path, default=Path("docs/viewer"), help="where the PNGs go (default docs/viewer)")
    ap.add_argument("--size", default="1600x1000", help="page size in CSS pixels (default 1600x1000)")
    ap.add_argument("--keep", action="store_true", help="keep the recordings (next to the PNGs)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    work = args.out if args.keep else Path(tempfile.mkdtemp(prefix="viewer-shots-"))
    try:
        for road, t in SHOTS.items():
            rrd = record(road, work)
            png = args.out / f"{road}.png"
            args.out.mkdir(parents=True, exist_ok=True)
            report = screenshot(rrd, png, t, args.size)
            print(f"{png}: {road} at t = {t:g} s")
            for line in report.splitlines():
                if "3D eye" in line or "warn" in line.lower() or "error" in line.lower():
                    print("  " + line)
    except (ScreenshotError, subprocess.CalledProcessError, subprocess.TimeoutExpired) as exc:
        print(f"screenshots: {exc}", file=sys.stderr)
        return 1
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
