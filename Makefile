# One entry point per job. Every target sets up .venv first (torch's CPU build before anything
# that depends on torch, or pip would fetch a multi-GB CUDA build).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.hope-installed

.PHONY: setup test fuzz demo demo-ablation train ablations bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@echo "setup: creating $(VENV) (about 1.5 minutes on a fresh machine)"
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "setup: [1/3] pip"
	$(PY) -m pip install -q --upgrade pip
	@echo "setup: [2/3] PyTorch, CPU build (torch==2.13.0), before anything that depends on it"
	$(PY) -m pip install -q torch==2.13.0
	@echo "setup: [3/3] this toolkit and its extras (dev, backbone)"
	$(PY) -m pip install -q -e '.[dev,backbone]'
	touch $(STAMP)
	@echo "setup: done. Put the commands (hope-convert, hope-synth, hope-train, ...) on PATH with:"
	@echo "    source $(VENV)/bin/activate"

test: $(STAMP)
	$(PY) -m pytest tests

# Every reader of foreign files under the property-based fuzzer at a large budget (CI runs it small):
# a 4 GiB address-space limit and a 10 s alarm per input; new inputs each run. FUZZ_EXAMPLES per reader.
FUZZ_EXAMPLES ?= 3000
fuzz: $(STAMP)
	$(PY) tests/test_fuzz_readers.py --examples $(FUZZ_EXAMPLES) --random --memory 4

demo: $(STAMP)
	$(PY) -m hope_model.demo --out demo_out

# the demo plus Table 4 in miniature: MANO-only and image-only models on the same data and steps
demo-ablation: $(STAMP)
	$(PY) -m hope_model.demo --out demo_out --ablation

train: $(STAMP)
	$(VENV)/bin/hope-train configs/paper.yaml

# Tables 3 and 4: train every row of configs/ablations/ (a GPU job), score each on the test split of
# ABLATION_STORES; the last row's eval/tables.md compares all rows (hope-eval --compare).
ABLATION_STORES ?= stores/opentouch stores/pvdb stores/dexycb stores/arctic
ablations: $(STAMP)
	set -e; compare=""; last=""; for c in configs/ablations/*.yaml; do \
	  n=$$(basename $$c .yaml); $(VENV)/bin/hope-train $$c; \
	  $(VENV)/bin/hope-eval runs/$$n/checkpoint_last.pt $(ABLATION_STORES) --out runs/$$n/eval $$compare; \
	  compare="$$compare --compare runs/$$n/eval/metrics.json"; last=runs/$$n/eval/tables.md; done; \
	echo "all rows: $$last"

bench: $(STAMP)
	$(PY) benchmarks/run_all.py --out bench_out

clean:
	rm -rf demo_out bench_out .pytest_cache
