"""Analysis that runs the plant and the control laws in one process: offline closed loop,
auto-tuning, the paper's comparison report and the sine-dwell frequency response."""
