"""The docs are run, not trusted: every runnable block of every page, the options and files every
command names, the links, the generated reference, and the site's strict build.

A mistyped option, a renamed file, a changed output or a dead link in any page fails here.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from doc_pages import ROOT, RUN, blocks, commands, matches, pages, repo_paths

from mr_hil.canbus.bus import free_port
from mr_hil.cli import reference

PAGES = pages()
BLOCKS = [b for p in PAGES for b in blocks(p)]
PROGRAMS = set(reference.COMMANDS)
# What a page's folder must not share with the repository (the page writes its own).
NOT_LINKED = {".git", "results", "report", "site", ".pytest_cache", ".hypothesis", "build"}
BLOCK_TIMEOUT_S = 300
PYTHON = ROOT / ".venv" / "bin" / "python"


def _ids(items):
    return [p.relative_to(ROOT).as_posix() for p in items]


def test_every_block_that_is_not_run_says_why():
    unsaid = [b.where for b in BLOCKS if b.lang in RUN and b.not_run == "(no reason given)"]
    assert not unsaid, f"blocks marked not run without a reason: {unsaid}"


def test_every_option_a_page_shows_is_one_of_the_command():
    wrong = []
    for block in (b for b in BLOCKS if b.lang == "sh"):
        for cmd in commands(block, PROGRAMS):
            known = reference.parser(cmd.program)._option_string_actions
            wrong += [f"{cmd.where}: {cmd.program} {w}" for w in cmd.words
                      if w.startswith("--") and len(w) > 2 and w.split("=")[0] not in known]
    assert not wrong, "options no command has:\n" + "\n".join(wrong)


def test_every_file_a_page_names_exists():
    missing = [f"{b.where}: {p}" for b in BLOCKS if b.lang == "sh" for p in repo_paths(b) if not (ROOT / p).exists()]
    assert not missing, "files the docs name that the repository lacks:\n" + "\n".join(missing)


def _anchors(path: Path) -> set[str]:
    """The heading anchors mkdocs (and GitHub) make: lower case, punctuation dropped, spaces to '-'."""
    out = set()
    for line in path.read_text(encoding="utf-8").splitlines():
        if m := re.match(r"^#{1,6}\s+(.*?)\s*$", line):
            text = re.sub(r"[`*_]", "", m[1]).lower()
            out.add(re.sub(r"\s+", "-", re.sub(r"[^\w\s-]", "", text)).strip("-"))
    return out


def test_the_readme_links_resolve():
    """The site's pages are checked by mkdocs --strict; the README is outside it."""
    readme = ROOT / "README.md"
    dead = []
    for target in re.findall(r"\]\(([^)\s]+)\)", readme.read_text(encoding="utf-8")):
        if re.match(r"^[a-z]+:", target):
            continue
        path, _, anchor = target.partition("#")
        file = (readme.parent / path) if path else readme
        if not file.exists() or anchor and file.suffix == ".md" and anchor not in _anchors(file):
            dead.append(target)
    assert not dead, f"README.md links to what is not there: {dead}"


@pytest.mark.skipif(sys.version_info[:2] != (3, 11), reason="argparse's help layout differs between Python "
                    "versions; the page is generated with 3.11, CI's Python")
def test_the_reference_page_is_the_generated_one():
    assert reference.PAGE.read_text(encoding="utf-8") == reference.page() + "\n", \
        "docs/guide/reference.md differs from the code: run `python -m mr_hil.cli.reference --write`"


def test_the_site_builds_strict(tmp_path):
    mkdocs = ROOT / ".venv" / "bin" / "mkdocs"
    if not mkdocs.exists():
        mkdocs = Path(shutil.which("mkdocs") or "mkdocs")
    done = subprocess.run([str(mkdocs), "build", "--strict", "--site-dir", str(tmp_path / "site")], cwd=ROOT,
                          capture_output=True, text=True, timeout=300, env=dict(os.environ, NO_MKDOCS_2_WARNING="1"), check=False)
    assert done.returncode == 0, done.stdout + done.stderr


# -- running the pages ----------------------------------------------------------------------------
def _folder(tmp_path: Path) -> Path:
    """A folder that looks like the repository to a user's commands, and keeps what they write."""
    for entry in ROOT.iterdir():
        if entry.name not in NOT_LINKED:
            (tmp_path / entry.name).symlink_to(entry)
    return tmp_path


def _run(block, folder: Path, env: dict) -> tuple[int, str]:
    argv = ["bash", "-e", "-c", block.text] if block.lang == "sh" else \
        [str(PYTHON if PYTHON.exists() else sys.executable), "-c", block.text]
    proc = subprocess.Popen(argv, cwd=folder, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        out, _ = proc.communicate(timeout=BLOCK_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        return -1, out + f"\n(timed out after {BLOCK_TIMEOUT_S} s)"
    finally:
        try:  # what the block left running in the background
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return proc.returncode, out


RUNNABLE = [p for p in PAGES if any(b.lang in RUN and not b.not_run for b in blocks(p))]


@pytest.mark.parametrize("page", RUNNABLE, ids=_ids(RUNNABLE))
def test_the_page_runs(page, tmp_path):
    """Every runnable block of the page, in order, in a folder of the page's own, on a port of its own."""
    folder = _folder(tmp_path)
    env = dict(os.environ, CI="true", PYTHONUNBUFFERED="1", MR_HIL_PORT=str(free_port()), COLUMNS="100")
    for block in (b for b in blocks(page) if b.lang in RUN and not b.not_run):
        status, out = _run(block, folder, env)
        assert status == block.exit, f"{block.where}: exit {status}, expected {block.exit}:\n{block.text}\n{out}"
        if block.output is not None:
            missing = matches(block.output.text, out)
            assert missing is None, f"{block.output.where}: the output shown differs from what\n{block.text}" \
                                    f"prints; no line matches\n  {missing}\nafter the lines before it in:\n{out}"


# -- what the code knows, written once ------------------------------------------------------------
METRIC_UNITS = [("_m_s1_75", "m/s^1.75"), ("_m_s2", "m/s²"), ("_ratio", "1"), ("_rad", "rad"), ("_m", "m"),
                ("_s", "s"), ("_v", "V")]


def test_the_metrics_table_is_every_metric_with_its_unit():
    from mr_hil.plant.metrics import flat_metrics
    from mr_hil.plant.params import load_parameters
    from mr_hil.plant.roads import make_road
    from mr_hil.plant.simulate import simulate

    page = (ROOT / "docs/guide/plant.md").read_text(encoding="utf-8")
    table = re.search(r"<!-- metrics table -->\n(.*?)<!-- /metrics table -->", page, re.DOTALL)
    assert table, "docs/guide/plant.md: the metrics table's markers are missing"
    shown = dict(re.findall(r"^\| `([\w.]+)` \| ([^|]+?) \|", table[1], re.MULTILINE))
    run = simulate(load_parameters(), make_road("bump1"), duration_s=0.5)
    metrics = {re.sub(r"^corners\.(FL|FR|RL|RR)\.", "corners.XX.", k) for k in flat_metrics(run.metrics())}
    assert set(shown) == metrics, f"metrics not in the table: {sorted(metrics - set(shown))}; " \
                                  f"in the table but not computed: {sorted(set(shown) - metrics)}"
    wrong = {k: u for k, u in shown.items() if u != next(unit for suffix, unit in METRIC_UNITS if k.endswith(suffix))}
    assert not wrong, f"units that are not the ones the names say: {wrong}"
