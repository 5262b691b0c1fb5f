# se23gen: every target creates and uses ./.venv on its own.
# The two set-up commands of the README are `make demo` and `make test`.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: install test demo codegen montecarlo bench flight flight-loaded lint clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,bench,cluster]'
	@touch $(STAMP)

# Editable install with the dev, bench and cluster extras, then the libraries
# of the committed generated/ sources (compiled with gcc; CasADi is not run).
install: $(STAMP)
	$(PY) -m se23gen build --all

# Every test, spread over PYTEST_WORKERS processes (pytest-xdist; the CI machine has 2 cores).
PYTEST_WORKERS ?= 2
test: install
	$(PY) -m pytest -n $(PYTEST_WORKERS)

# The main job: regenerate the C, verify the error dynamics, reproduce the
# paper's comparison on both scenarios (tables, figures, report.md) and run the
# Monte-Carlo campaigns; everything lands under report/.
demo: install
	@mkdir -p report
	$(PY) -m se23gen codegen --all
	$(PY) -m se23gen verify --json report/verify.json
	$(PY) -m se23gen compare --scenario paper --json report/paper.json --plots report/paper
	$(PY) -m se23gen compare --scenario realistic --json report/realistic.json --plots report/realistic
	$(PY) -m se23gen compare --scenario aggressive --backend c \
	  --controllers mpc-preview,mpc,lqr,pid --json report/aggressive.json --plots report/aggressive
	$(MAKE) --no-print-directory montecarlo
	@echo "demo: wrote report/verify.json, report/{paper,realistic,aggressive}/ (report.md, JSON, PNG), report/mc_*.json"

# Cohen-style robustness: 500 seeded runs per SE_2(3) controller, generated C backend;
# and the preview MPC's 500 in the aggressive scenario's limits (starts inside its fence).
montecarlo: install
	@mkdir -p report
	for c in mpc lqr mpc-paper; do \
	  $(PY) -m se23gen montecarlo --controller $$c --runs 500 --backend c --no-progress --json report/mc_$$c.json || exit 1; \
	done
	$(PY) -m se23gen montecarlo --scenario aggressive --controller mpc-preview --runs 500 \
	  --backend c --no-progress --json report/mc_aggressive_mpc-preview.json

# Regenerate every packaged config into generated/NAME/ and build it; afterwards
# `git diff --exit-code generated/` is a meaningful check (output is reproducible).
codegen: install
	$(PY) -m se23gen codegen --all

bench: install
	@mkdir -p report
	$(PY) -m se23gen bench --json report/bench.json

# The firmware_bridge timing measurement: `se23gen sitl` in the background,
# `se23gen fly` for 60 s against it, then `plot-log` (figures + late-cycle table)
# into report/flight/.  FLY="--spin" (or any other fly options) is passed on.
FLY ?=
flight: install
	@mkdir -p report/flight
	@$(PY) -m se23gen sitl --log report/flight/truth.csv > report/flight/sitl.out 2>&1 & \
	  sitl=$$!; sleep 2; \
	  $(PY) -m se23gen fly --controller mpc --duration 60 --json report/flight/fly.json \
	    --log report/flight/fly.npz $(FLY); rc=$$?; \
	  kill $$sitl; wait $$sitl; \
	  test $$rc -eq 0 && $(PY) -m se23gen plot-log report/flight/fly.npz --out report/flight; \
	  exit $$rc

# The same flight beside BUSY processes that keep a core busy each (at NICE), after a
# quiet one in the same run: one row of the loop-under-load table each, printed.
BUSY ?= 2
NICE ?= 0
DURATION ?= 60
KIND ?= cpu
flight-loaded: install
	$(PY) -m firmware_bridge.loaded_flight --busy $(BUSY) --nice $(NICE) --kind $(KIND) \
	  --duration $(DURATION) --quiet-too -- $(FLY)

# ruff on the Python; clang-format (.clang-format) on the rendered C of generated/, as
# written: the templates emit that style themselves (CasADi's se23_model.* are not ours).
lint: install
	$(PY) -m ruff check se23gen firmware_bridge tests
	$(PY) -m ruff format --check se23gen firmware_bridge tests
	@command -v clang-format >/dev/null 2>&1 || { \
	  echo "lint: clang-format not found; it checks generated/ against .clang-format" \
	    "(Debian: apt-get install clang-format)" >&2; exit 1; }
	clang-format --dry-run --Werror \
	  $(filter-out %/se23_model.c %/se23_model.h,$(wildcard generated/*/*.c generated/*/*.h))

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .ruff_cache report
