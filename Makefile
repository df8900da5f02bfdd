# Two entry points: `make demo` (set up, then train + evaluate on the built-in synthetic benchmark)
# and `make test` (set up, then run the test suite). Both create .venv on first use.
PY := .venv/bin/python
STAMP := .venv/.installed

$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

.PHONY: setup demo test bench gpu-check notebooks
setup: $(STAMP)

demo: $(STAMP)
	$(PY) -m h3o.fit --conf conf/synthetic.yaml

test: $(STAMP)
	$(PY) -m ruff check h3o tests
	$(PY) -m pytest -q -n 2 --dist loadfile

bench: $(STAMP)
	$(PY) -m h3o.bench --conf conf/occ3d_nuscenes.yaml

# Run every notebook again and store it with its outputs (h3o/notebooks.py; a few minutes on 2 CPU cores)
notebooks: $(STAMP)
	$(PY) -m h3o.notebooks

# One GPU: paper-setting inference (fp32, bf16) and 30 training steps with all heads, one table
gpu-check: $(STAMP)
	$(PY) -m h3o.bench.gpu_check --conf conf/occ3d_nuscenes.yaml
