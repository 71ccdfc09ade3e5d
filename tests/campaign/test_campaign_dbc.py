"""A campaign's contract: `[campaign] dbc = ...` resolved (the campaign's folder, else a shipped
DBC by name), checked when the file is read, and passed to both processes and the offline runs."""

import pytest

from mr_hil.campaign.file import CampaignError, load_campaign
from mr_hil.campaign.runner import CaseRunner
from mr_hil.dbc.contract import FD_DBC

CASE = '[[case]]\nname = "a"\nroad = "bump1"\n\n[[case.expect]]\nmetric = "peak_heave_m"\nmax = 1.0\n'


def write(tmp_path, dbc_line):
    path = tmp_path / "c.toml"
    path.write_text(f'[campaign]\nname = "x"\nlaw = "pid"\n{dbc_line}\n\n{CASE}')
    return path


def test_a_shipped_contract_by_name_or_a_file_beside_the_campaign(tmp_path):
    assert load_campaign(write(tmp_path, 'dbc = "suspension_fd.dbc"')).dbc == str(FD_DBC)
    (tmp_path / "mine.dbc").write_text(FD_DBC.read_text())
    campaign = load_campaign(write(tmp_path, 'dbc = "mine.dbc"'))
    assert campaign.dbc == str(tmp_path / "mine.dbc")
    runner = CaseRunner(campaign, None, None)
    assert runner.dbc_arguments() == ["--dbc", str(tmp_path / "mine.dbc")]
    assert load_campaign(write(tmp_path, "")).dbc is None


@pytest.mark.parametrize("line, message", [
    ('dbc = "none.dbc"', "[campaign]: dbc = 'none.dbc': "),
    ('dbc = 5', "[campaign]"),
])
def test_a_contract_that_cannot_serve_is_named(tmp_path, line, message):
    with pytest.raises(CampaignError, match=message.replace("[", r"\[").replace("]", r"\]")):
        load_campaign(write(tmp_path, line))
