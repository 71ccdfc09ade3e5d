"""The paper's results reproduced offline: the comparison report (`hil-report`), the auto-tuner and the
sine-dwell frequency response."""

# The tuner's cost in words (also the help of hil-report and the tuner, which must not load the kernels for it).
TUNED_LAWS = ("fuzzy", "pid")  # the laws the tuner searches (paper.tuning.SEARCH's keys, a test checks)
COST_TEXT = "J = mean over bump1, bump2 of (0.5 peak heave + 0.5 Wk-RMS heave accel), each relative to passive"
