"""Generic CAN: a DBC as a contract, SecOC, opening a python-can bus, a node's port, bus load.

Light to import: the modules load cantools and python-can; this holds only what a command line
needs before them."""

BUS_LOAD_LIMIT = 0.50  # refuse configurations above half the bitrate (docs/contract.md)
ASAMMDF_MISSING = "needs asammdf (pip install '.[mdf]')"  # MDF4 files: CAN logs (.mf4) and the plant's time series
REJECT_REASONS = ("unknown_id", "length", "crc", "mac", "replayed", "stale", "counter", "range")  # a Parser's
