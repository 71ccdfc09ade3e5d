"""What hil-test writes about a campaign: junit.xml for CI, report.md for people, a figure per case.

junit.xml follows the common JUnit XML schema (Jenkins, GitLab, GitHub test reporters): one
<testsuite> for the campaign, one <testcase> per case; a failed expectation is a <failure> whose
message names the metric, the limit and the measured value; a case that could not run is an
<error>; a case not run (interrupted, left out with --case, or unable to run in --mode) is
<skipped>. A case's first check is its run verdict (clean, degraded, invalid) against the one it
accepts; report.md shows it in the table. A case with DTC expectations also lists the DTCs read
from the ECU over UDS (code, status byte, its bits) in its <system-out> and its report.md section.
"""

from __future__ import annotations

import datetime
import os
import xml.etree.ElementTree as ET
from pathlib import Path

from mr_hil.dbc import CORNERS
from mr_hil.diag.dtc import status_words

from .file import PASSIVE, folder_name, law_label

WORDS = {"passed": "PASS", "failed": "FAIL", "error": "ERROR", "interrupted": "INTERRUPTED", "not run": "not run"}


def status_counts(results) -> dict:
    return {s: sum(r.status == s for r in results) for s in ("passed", "failed", "error", "interrupted", "not run")}


def write_junit(campaign, results, path: Path, wall_s: float) -> None:
    n = status_counts(results)
    attrs = {"name": campaign.name, "tests": str(len(results)), "failures": str(n["failed"]),
             "errors": str(n["error"]), "skipped": str(n["interrupted"] + n["not run"]), "time": f"{wall_s:.3f}"}
    suites = ET.Element("testsuites", attrs)
    suite = ET.SubElement(suites, "testsuite", {**attrs, "timestamp": _now(), "file": str(campaign.path)})
    props = ET.SubElement(suite, "properties")
    for name, value in (("mode", campaign.mode), ("campaign_file", str(campaign.path)),
                        ("rate_hz", "" if campaign.rate_hz is None else f"{campaign.rate_hz:g}")):
        ET.SubElement(props, "property", name=name, value=value)
    classname = f"hil-test.{folder_name(campaign.name)}"
    for r in results:
        case = ET.SubElement(suite, "testcase", name=r.case.name, classname=classname, time=f"{r.wall_s:.3f}")
        if r.status == "failed":
            failed = [k for k in r.checks if not k.passed]
            node = ET.SubElement(case, "failure", message="; ".join(k.text for k in failed), type="expectation")
            node.text = "\n".join(("ok   " if k.passed else "FAIL ") + k.text for k in r.checks)
        elif r.status == "error":
            ET.SubElement(case, "error", message=r.error or "the case could not run", type="run")
        elif r.status in ("interrupted", "not run"):
            ET.SubElement(case, "skipped", message=r.error or "not run (left out with --case)")
        out = [f"mode: {r.case.mode}"] + ([k.text for k in r.checks if k.passed] if r.status == "passed" else [])
        out += [f"{name}: {line}" for name, line in r.verdicts.items()]
        out += [f"DTC {line}" for line in dtc_lines(r)]
        out += [f"files: {r.folder}"] if r.status != "not run" else []
        if out:
            ET.SubElement(case, "system-out").text = "\n".join(out)
    ET.indent(suites)
    ET.ElementTree(suites).write(path, encoding="utf-8", xml_declaration=True)


def dtc_lines(r) -> list[str]:
    """The DTCs read from the ECU at the end of a case: "C1201-87 0x2E (testFailedThisOperationCycle, ...)"."""
    if r.dtcs is None:
        return [f"not read: {r.dtc_error}"] if r.dtc_error else []
    return [f"{code} 0x{s:02X} ({', '.join(status_words(s)) or 'no bit set'})" for code, s in sorted(r.dtcs.items())] \
        or ["none reported"]


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _cell(text) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _settings(case) -> str:
    parts = [case.mode, Path(case.road).name]
    parts += [f"{case.speed_kmh:g} km/h"] if case.speed_kmh is not None else []
    parts += [f"{case.run_duration_s:g} s"]
    parts += [f"seed {case.seed}"] if case.seed is not None else []
    parts += [f"law `{law_label(case.law)}`"]
    parts += [f"fault `{case.fault}`"] if case.fault else []
    parts += [f"accepts a {case.verdict} run"] if case.verdict != "clean" else []
    parts += [f"params `{k} = {v}`" for k, v in case.params.items()]
    parts += [f"calibration `{k} = {v}`" for k, v in case.calibration.items()]
    return ", ".join(parts)


def write_report(campaign, results, path: Path, wall_s: float) -> None:
    n = status_counts(results)
    head = [f"# hil-test: {campaign.name}", "",
            f"Campaign file `{campaign.path}`, {_modes(results)}, {_now()}, {wall_s:.0f} s: "
            f"**{n['passed']} of {len(results) - n['not run']} cases passed**"
            + "".join(f", {n[s]} {s if s != 'error' else 'could not run'}" for s in ("failed", "error", "interrupted")
                      if n[s]) + (f" ({n['not run']} not run)" if n["not run"] else "") + ".", "",
            "| case | mode | law | road | run verdict | verdict | checks |", "|---|---|---|---|---|---|---|"]
    for r in results:
        checks = "<br>".join(("✔ " if k.passed else "✘ ") + _cell(k.text) for k in r.checks) or _cell(r.error or "")
        head.append(f"| {_cell(r.case.name)} | {r.case.mode} | `{_cell(law_label(r.case.law))}` | "
                    f"{_cell(Path(r.case.road).name)} | {_run_verdict(r)} | **{WORDS[r.status]}** | {checks} |")
    body = []
    base = path.parent
    for i, r in enumerate(results, start=1):
        if r.status == "not run":
            continue
        body += ["", f"## {i}. {r.case.name}: {WORDS[r.status]}", "", _settings(r.case) + ".", ""]
        if r.verdicts:
            body += ["Runs: " + "; ".join(f"{name}: {line}" for name, line in r.verdicts.items()) + ".", ""]
        if r.error:
            body += [f"**{r.error}**", ""]
        if r.checks:
            body += ["| check | measured | limit | verdict |", "|---|---|---|---|"]
            for k in r.checks:
                e = k.expectation
                measured = "not measured" if k.quantity is None else k.quantity if isinstance(k.quantity, str) \
                    else f"{k.quantity:.6g}"
                if e.relative_to is not None and k.value is not None and k.reference is not None:
                    measured += f" ({k.value:.6g} vs {k.reference:.6g} {law_label(e.relative_to)})"
                body.append(f"| `{_cell(e.quantity)}` | {measured} | {e.limits} | {'pass' if k.passed else '**FAIL**'} |")
            body.append("")
        if r.dtcs is not None or r.dtc_error:
            body += ["DTCs read from the ECU at the end of the case (UDS ReadDTCInformation, status mask 0xFF):", ""]
            body += [f"- `{line.partition(' ')[0]}` {line.partition(' ')[2]}" if r.dtcs else f"- {line}"
                     for line in dtc_lines(r)] + [""]
        if r.figure is not None:
            body += [f"![{_cell(r.case.name)}]({_link(r.figure, base)})", ""]
        files = sorted(p.name for p in r.folder.iterdir() if p.is_file()) if r.folder.is_dir() else []
        if files:
            body += [f"Files in [`{_link(r.folder, base)}/`]({_link(r.folder, base)}/): " + ", ".join(files) + ".", ""]
        if r.commands:
            body += ["Run by hand:", "", "```sh", *r.commands.values(), "```"]
    path.write_text("\n".join(head + body) + "\n", encoding="utf-8")


def _modes(results) -> str:
    """"mode **lockstep**", or "modes **lockstep** 2, **offline** 1" for the cases run in several."""
    counts = {}
    for r in results:
        counts[r.case.mode] = counts.get(r.case.mode, 0) + 1
    if len(counts) == 1:
        return f"mode **{next(iter(counts))}**"
    return "modes " + ", ".join(f"**{mode}** {n}" for mode, n in counts.items())


def _run_verdict(r) -> str:
    """The worst verdict of the case's processes ("" before they ran)."""
    health = [k.quantity for k in r.checks if k.expectation.metric == "verdict"]
    return health[0] if health else ""


def _link(target: Path, base: Path) -> str:
    return Path(os.path.relpath(target, base)).as_posix()


def _columns(folder: Path, names: list[str]) -> dict | None:
    """Columns of a run's time series (csv, parquet or mf4), or None when it wrote none."""
    from pyarrow import csv, parquet  # lazy: pyarrow costs 0.15 s at start-up; hil-test --help must not wait

    if (folder / "timeseries.csv").exists():
        table = csv.read_csv(folder / "timeseries.csv", convert_options=csv.ConvertOptions(include_columns=names))
    elif (folder / "timeseries.parquet").exists():
        table = parquet.read_table(folder / "timeseries.parquet", columns=names)
    elif (folder / "timeseries.mf4").exists():
        return _mf4_columns(folder / "timeseries.mf4", names)
    else:
        return None
    return {name: table.column(name).to_numpy() for name in names}


def _mf4_columns(path: Path, names: list[str]) -> dict:
    """Columns of an MDF4 time series (t_s its master channel)."""
    from asammdf import MDF  # lazy: asammdf costs 0.5 s to import; only campaigns run with --timeseries mf4 read it

    with MDF(path) as mdf:
        signals = mdf.select([name for name in names if name != "t_s"])
        return {"t_s": signals[0].timestamps, **{s.name: s.samples for s in signals}}


def plot_case(result) -> Path | None:
    """DIR/<case>/figure.png: body heave of the case against its references, and its damper voltages.
    None without matplotlib (the report's extra: pip install 'mr-suspension-hil[report]')."""
    try:
        import matplotlib  # lazy: an optional extra, 0.2 s at start-up
    except ImportError:
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    case_cols = _columns(result.folder, ["t_s", "x5", "v1", "v2", "v3", "v4"])
    if case_cols is None:
        return None
    fig, (heave, volts) = plt.subplots(2, 1, sharex=True, figsize=(8, 5.5), gridspec_kw={"height_ratios": [3, 2]})
    heave.plot(case_cols["t_s"], 1e3 * case_cols["x5"], color="tab:red", lw=1.6,
               label=f"{law_label(result.case.law)} (this case)")
    for ref, (folder, _) in result.references.items():
        cols = _columns(folder, ["t_s", "x5"])
        if cols is not None:
            style = {"color": "k", "lw": 1.0} if ref == PASSIVE else {"lw": 1.0, "ls": "--"}
            heave.plot(cols["t_s"], 1e3 * cols["x5"], label=f"{law_label(ref)} (reference, offline)", **style)
    heave.set_title(f"{result.case.name}: {WORDS[result.status]}", fontsize=10)
    for i, corner in enumerate(CORNERS, start=1):
        volts.plot(case_cols["t_s"], case_cols[f"v{i}"], lw=0.8, label=corner)
    volts.set_xlabel("time [s]")
    for axes, label, ncol in ((heave, "body heave x5 [mm]", 1), (volts, "applied voltage [V]", 4)):
        axes.set_ylabel(label)
        axes.grid(alpha=0.3)
        axes.legend(loc="upper right", fontsize=8, ncol=ncol)
    fig.tight_layout()
    path = result.folder / "figure.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
