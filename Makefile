# voxfuse: `make demo` and `make test` do all set-up on a fresh machine.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test bench prior clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (voxfuse needs Python 3.11)"; exit 1; }
	@# Open3D (TSDF baseline) needs libusb-1.0 from the system.
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || { apt-get update -qq && apt-get install -y -qq libusb-1.0-0; } || \
		{ echo "error: Open3D needs the system package libusb-1.0-0 (apt-get install libusb-1.0-0)"; exit 1; }
	@# The viewer's browser test drives Debian's Chromium through Playwright (no browser download).
	@test -x /usr/bin/chromium || { apt-get update -qq && apt-get install -y -qq chromium; } || \
		{ echo "error: the viewer test needs the system package chromium (apt-get install chromium)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/voxfuse demo --out demo_output

test: $(STAMP)
	$(PY) -m pytest -q -rs

bench: $(STAMP)
	$(PY) benchmarks/lego.py --out bench_output
	$(PY) benchmarks/render_speed.py --out bench_output
	$(PY) benchmarks/redkitchen.py --out bench_output
	$(PY) benchmarks/simulator.py --out bench_output
	$(PY) benchmarks/chairs.py --out bench_output
	$(PY) benchmarks/redkitchen_geometry.py --out bench_output
	$(PY) benchmarks/cold_start.py --out bench_output
	$(PY) benchmarks/refine_poses.py --out bench_output
	$(PY) benchmarks/euroc_imu.py --out bench_output
	$(PY) benchmarks/tracking.py --out bench_output/tracking
	$(PY) benchmarks/stream.py --out bench_output
	$(PY) benchmarks/viewer.py --out bench_output
	$(PY) benchmarks/robustness.py --out bench_output
	$(PY) benchmarks/fox.py --out bench_output

# Retrain the shipped prior (models/prior_default.pt): build the procedural training objects and the
# real test objects when missing, then an hour of 2-process DDP training (see models/README.md).
PRIOR_DATA := bench_output/prior_data
SIM_OPTS := --trajectory sphere --views 24 --size 128 --depth-noise kinect --workers 1
prior: $(STAMP)
	test -f $(PRIOR_DATA)/procedural/manifest.json || $(VENV)/bin/voxfuse dataset build \
		--procedural chair=300,table=300,sofa=300 --out $(PRIOR_DATA)/procedural $(SIM_OPTS)
	test -f $(PRIOR_DATA)/real/manifest.json || $(VENV)/bin/voxfuse dataset build \
		--meshes ../shared/data/shapenet_chairs ../shared/data/furniture_meshes --test-fraction 1.0 \
		--out $(PRIOR_DATA)/real $(SIM_OPTS)
	$(PY) benchmarks/prior.py --stages train,export --minutes 60

clean:
	rm -rf $(VENV) demo_output bench_output
