# The README's two commands: `make demo` (the main job) and `make test`. Both install first.
# Python and pip of the current environment (activate a venv first to keep the install apart).
PYTHON ?= python3
PIP ?= $(PYTHON) -m pip
# torch first: a bare `torch` requirement would pull PyPI's multi-GB CUDA build on Linux. This
# project's machines find a CPU wheel of it on their disk; elsewhere pass the CPU index:
#   make demo TORCH_INDEX=https://download.pytorch.org/whl/cpu
TORCH ?= torch==2.13.0
TORCH_INDEX ?=
DEMO_DIR ?= logs/demo
DEMO_DATASET ?= rcql/hopper/medium-v0
STAMP := build/.installed
PYTEST_ARGS ?= -q

.PHONY: install demo test lint clean-demo

# Reinstall whenever pyproject.toml changes; `make install` forces it.
$(STAMP): pyproject.toml
	$(PIP) install $(TORCH) $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(PIP) install -e ".[test,ray,optuna]"
	@mkdir -p $(dir $(STAMP)) && touch $(STAMP)

install:
	@rm -f $(STAMP)
	@$(MAKE) --no-print-directory $(STAMP)

# Main job: train RCQL on the shipped Hopper dataset, plot its learning curve, evaluate the model
# and print its D4RL-normalized score next to the dataset's own (behavior) score.
demo: $(STAMP)
	rm -rf $(DEMO_DIR)
	$(PYTHON) -m rcql_sb3.train --algo rcql --dataset $(DEMO_DATASET) -f $(DEMO_DIR) --eval-freq 500 --eval-episodes 5 --num-threads 1 --seed 0
	$(PYTHON) -m rcql_sb3.plot $(DEMO_DIR) -o $(DEMO_DIR)/learning_curves.png
	$(PYTHON) -m rcql_sb3.evaluate --algo rcql --dataset $(DEMO_DATASET) -f $(DEMO_DIR) -n 10
	@echo "logs, model and evaluations.npz: $$(ls -d $(DEMO_DIR)/rcql/*_1); learning curve: $(DEMO_DIR)/learning_curves.png"

# pytest exits 5 when it collects nothing: say so (an empty run is a broken suite here, not a pass).
test: $(STAMP)
	@$(PYTHON) -m pytest $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: is tests/ there and importable?"; fi; \
	exit $$rc

lint: $(STAMP)
	$(PYTHON) -m ruff check .
