"""The DTC store: ISO 14229-1 status bits through tests, operation cycles and clears; the SAE codes."""

import pytest

from mr_hil.diag.dtc import (
    AVAILABILITY_MASK,
    CLEARED,
    CONFIRMED,
    FAILED_SINCE_CLEAR,
    NOT_COMPLETED_THIS_CYCLE,
    PENDING,
    TEST_FAILED,
    TEST_FAILED_THIS_CYCLE,
    WARNING_INDICATOR,
    Dtc,
    DtcStore,
    dtc_code,
    dtc_number,
    status_words,
)

A, B, CAL = 0x520187, 0x520281, 0x530056


def store(**kw):
    return DtcStore([Dtc(A, "a"), Dtc(B, "b"), Dtc(CAL, "calibration")], calibration_dtc=CAL, **kw)


@pytest.mark.parametrize("code, number", [("C1201-87", 0x520187), ("P0000-00", 0), ("U3FFF-FF", 0xFFFFFF),
                                          ("B1234-56", 0x923456), ("C1300-56", 0x530056)])
def test_sae_codes_round_trip(code, number):
    assert dtc_number(code) == number
    assert dtc_code(number) == code


@pytest.mark.parametrize("bad", ["C1201", "X1201-87", "C4201-87", "C12G1-87", "C1201-8"])
def test_a_malformed_code_is_refused_with_the_form(bad):
    with pytest.raises(ValueError, match="C1201-87"):
        dtc_number(bad)


def test_power_on_and_clear_leave_the_not_completed_bits():
    s = store()
    assert s.status == {A: CLEARED, B: CLEARED, CAL: CLEARED} and CLEARED == 0x50
    assert status_words(CLEARED) == ["testNotCompletedSinceLastClear", "testNotCompletedThisOperationCycle"]


def test_a_failed_test_sets_failed_pending_confirmed_and_since_clear():
    s = store()
    s.report(A, failed=True)
    assert s.status[A] == TEST_FAILED | TEST_FAILED_THIS_CYCLE | PENDING | CONFIRMED | FAILED_SINCE_CLEAR == 0x2F
    assert s.status[B] == CLEARED  # the other DTC untouched
    s.report(A, failed=False)  # passed again: testFailed goes, the history stays
    assert s.status[A] == TEST_FAILED_THIS_CYCLE | PENDING | CONFIRMED | FAILED_SINCE_CLEAR
    assert s.occurrences[A] == 1
    s.report(A, failed=True)
    assert s.occurrences[A] == 2


def test_a_passed_test_clears_only_the_not_completed_bits():
    s = store()
    s.report(B, failed=False)
    assert s.status[B] == 0


def test_operation_cycles_pending_and_confirmation_after_two_cycles():
    s = store(confirm_after=2)
    s.report(A, failed=True)
    assert s.status[A] & CONFIRMED == 0 and s.status[A] & PENDING  # one failed cycle: pending, not confirmed
    s.new_operation_cycle()
    assert s.status[A] == PENDING | FAILED_SINCE_CLEAR | NOT_COMPLETED_THIS_CYCLE | TEST_FAILED
    s.report(A, failed=True)  # the second failed cycle confirms it
    assert s.status[A] & CONFIRMED
    s.new_operation_cycle()
    s.report(A, failed=False)  # a cycle that completed without failure ...
    s.new_operation_cycle()
    assert s.status[A] & PENDING == 0  # ... clears pending at its end
    assert s.status[A] & CONFIRMED  # confirmed stays until a clear
    s.new_operation_cycle()  # a cycle that did not complete its test leaves pending as it was
    s.clear()
    assert s.status[A] == CLEARED and s.occurrences[A] == 0


def test_pending_stays_through_a_cycle_that_never_tested():
    s = store()
    s.report(A, failed=True)
    s.new_operation_cycle()
    s.new_operation_cycle()  # no test completed in the cycle before
    assert s.status[A] & PENDING


def test_clear_one_dtc():
    s = store()
    s.report(A, failed=True)
    s.report(B, failed=True)
    s.clear(A)
    assert s.status[A] == CLEARED and s.status[B] & CONFIRMED
    with pytest.raises(KeyError):
        s.clear(0x123456)


def test_matching_by_status_mask_never_reports_the_warning_indicator():
    s = store()
    s.report(A, failed=True)
    assert s.matching(CONFIRMED) == [(A, s.status[A])]
    assert s.matching(WARNING_INDICATOR) == []
    assert len(s.matching(0xFF)) == 3  # every DTC has a bit (not completed) set
    assert AVAILABILITY_MASK == 0x7F


def test_calibration_rejected_and_accepted():
    s = store()
    s.report_calibration_rejected("pid.p_v_per_m", 1e9)
    assert s.status[CAL] & (TEST_FAILED | CONFIRMED) == TEST_FAILED | CONFIRMED
    assert s.calibration_rejected == [("pid.p_v_per_m", 1e9)]
    s.report_calibration_accepted("pid.p_v_per_m")
    assert s.status[CAL] & TEST_FAILED == 0 and s.status[CAL] & CONFIRMED
    with pytest.raises(ValueError, match="no calibration DTC"):
        DtcStore([Dtc(A, "a")]).report_calibration_rejected("k", 1)


def test_duplicate_numbers_are_refused():
    with pytest.raises(ValueError, match="unique"):
        DtcStore([Dtc(A, "a"), Dtc(A, "again")])
