# make demo   set up (first time) and run the main job
# make test   set up (first time) and run the tests
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test docs report bench bench-quick soak screenshots setup clean kernels

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,report,mdf,fmi,diag,docs]'
	@touch $(STAMP)

# The kernels compiled ahead of time for fast starts (docs/guide/startup.md): built once per source
# version, in seconds when built already; without a C compiler the JIT serves (said in one line).
kernels: $(STAMP)
	@$(BIN)/python -m mr_hil.cli.kernels --build || echo "kernels: not built ahead of time; the JIT serves"

# The main job: controller and plant as two processes on the host-local virtual bus, on a UDP
# port of their own (a free one unless PORT=N is given), so two benches on one host never meet.
DEMO_OUT ?= results/demo
# SCHED_FIFO for both loops where the OS allows it (skipped quietly where not): on a shared machine it
# is what keeps a real-time run clean (docs/guide/bench.md, 'The verdict'); `make demo RT=` runs without it.
RT ?= --rt-priority 10
demo: $(STAMP) kernels
	@mkdir -p $(DEMO_OUT)
	@port=$${PORT:-$$($(BIN)/python -m mr_hil.cli.bus --free-port)} || exit 2; \
	$(BIN)/controller --bus virtual --port $$port --law fuzzy --once --out $(DEMO_OUT) --can-log $(DEMO_OUT)/bus.blf \
	    --save $(DEMO_OUT)/controller.rrd $(RT) & \
	$(BIN)/plant-emulator --road bump1 --bus virtual --port $$port --out $(DEMO_OUT) --save $(DEMO_OUT)/plant.rrd $(RT); \
	status=$$?; wait; test -f $(DEMO_OUT)/plant.rrd || exit $$status; \
	CI=true $(BIN)/rerun rrd merge $(DEMO_OUT)/plant.rrd $(DEMO_OUT)/controller.rrd -o $(DEMO_OUT)/demo.rrd 2>/dev/null && \
	echo "recording: $(DEMO_OUT)/demo.rrd (open it with: $(BIN)/rerun $(DEMO_OUT)/demo.rrd)"; \
	exit $$status  # 0 clean, 3 degraded (the plant's last line says why)

# The guide's pictures of the rerun viewer (docs/viewer/), from fresh lockstep runs; needs Chromium
# (Debian: apt-get install chromium libegl-mesa0 libgl1-mesa-dri fonts-dejavu-core).
screenshots: $(STAMP)
	$(BIN)/python -m mr_hil.cli.screenshots --out docs/viewer

test: $(STAMP) kernels
	$(BIN)/python -m pytest

# The user guide as a static site in site/ (offline; --strict: a broken link or anchor stops it).
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

bench: $(STAMP) kernels
	$(BIN)/python -m bench

# 30 minutes of plant + ECU in real time with recordings and CAN logs: memory, files, timing over time.
soak: $(STAMP)
	$(BIN)/python -m bench.soak --out results/soak

bench-quick: $(STAMP) kernels
	$(BIN)/python -m bench --quick --out results/bench-quick.json

report: $(STAMP) kernels
	$(BIN)/hil-report --out report

clean:
	rm -rf $(VENV) results site *.egg-info
