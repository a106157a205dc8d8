# Two commands on a fresh machine: `make demo` and `make test`. Everything else is built on them.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# `make demo QUICK=1`: the same pipeline at toy scale (minutes), in its own folder; `make demo FULL=1`: the larger
# run (about 66 min) the docs' figures before stop 53 came from, in its own folder
QUICK ?=
FULL ?=
DEMO_OUT ?= $(if $(QUICK),runs/demo-quick,$(if $(FULL),runs/demo-full,runs/demo))
DEMO_FLAGS := $(if $(QUICK),--quick,$(if $(FULL),--full,))

# glibc's malloc backs the large buffers XLA allocates for each run of a program with transparent huge pages
# (madvise), so that a buffer freed and allocated again costs one page fault per 2 MiB instead of per 4 KiB. The
# fresh-clone demo took 634 million page faults and 1,248 s of system time without it; a denoising scorer's batch
# ran 17 % faster with it, to the same bits (benchmarks/denoise_speed.py). Read by glibc >= 2.35 when a process starts
# (older ones and other systems ignore it); set GLIBC_TUNABLES= to turn it off.
export GLIBC_TUNABLES ?= glibc.malloc.hugetlb=1

.PHONY: demo test test-numerics install check-data clean-demo demo-data train-coarse eval-coarse train-vae train-verifier train-world eval-world \
        refine-eval servo

# The stamp is remade whenever pyproject.toml changes, so a new dependency installs itself.
# --no-compile: pip would byte-compile every module of every package (its step 27.6 s against 13.1 s here); Python
# compiles the modules a command imports, once, when it first imports them.
$(VENV)/.installed: pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "dreamnav-jax needs Python >= 3.11; found " + sys.version.split()[0] + " (set PYTHON=...)")'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet --no-compile -e '.[test]'
	@touch $@

install: $(VENV)/.installed

demo: install
	$(VENV)/bin/dreamnav demo --out $(DEMO_OUT) $(DEMO_FLAGS)

# The suite runs in TEST_WORKERS processes (pytest-xdist), a test file to a process so that module fixtures are
# built once: JAX compiles take one core each, and two processes use both (10.7 min instead of 14.3 on 2 cores).
# TEST_WORKERS=0 runs in this process (for a debugger), TEST_WORKERS=auto one per core.
TEST_WORKERS ?= 2
# pytest exits 5 when it collects no test (e.g. a -k filter that matches nothing): say so and pass.
test: install
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile $(PYTEST_ARGS); rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests"; exit 0; fi; \
	exit $$rc

# The suite as another machine computes it (not part of `make test`), once per variant: "isa" limits XLA's code to
# SSE4.2 with its older fusion emitters (which the plain suite and "fastmath" run too: conftest's
# `compiles.fast_compiles`; the compute-bound programs keep the newer, `compiles.COMPUTE_BOUND`), "fastmath" lets XLA
# reorder sums (SSE4.2, fast math); both run LAPACK on
# OpenBLAS's Prescott kernels (jnp.linalg.inv runs scipy's OpenBLAS, which picks its kernels by the CPU whatever
# XLA's flags say). A tolerance tighter than the float32 error of its paths fails here before it fails on a
# user's machine; tools/tolerance_margins.py then lists the comparisons nearest their tolerance. x86-64 only (the
# flags name x86 instruction sets). "isa" compiles at LLVM's level 3, as users' commands do; "fastmath" at the
# suite's level 0 (conftest adds it where no level is named). NUMERICS_VARIANTS=isa runs one.
NUMERICS_VARIANTS ?= isa fastmath
NUMERICS_OPENBLAS ?= Prescott
NUMERICS_DIR      ?= runs/test-numerics
test-numerics: install
	@rm -rf $(NUMERICS_DIR); failed=""; \
	for variant in $(NUMERICS_VARIANTS); do \
	  case $$variant in \
	    isa) flags="--xla_cpu_max_isa=SSE4_2 --xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=3" ;; \
	    fastmath) flags="--xla_cpu_max_isa=SSE4_2 --xla_cpu_enable_fast_math=true" ;; \
	    *) echo "make test-numerics: NUMERICS_VARIANTS holds '$$variant', not isa or fastmath"; exit 2 ;; \
	  esac; \
	  echo "== test-numerics $$variant: XLA_FLAGS='$$flags' OPENBLAS_CORETYPE=$(NUMERICS_OPENBLAS)"; \
	  XLA_FLAGS="$$flags" OPENBLAS_CORETYPE=$(NUMERICS_OPENBLAS) TOLERANCE_MARGINS_DIR=$(NUMERICS_DIR)/$$variant \
	  PYTHONPATH=tools $(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile -p tolerance_margins $(PYTEST_ARGS); \
	  rc=$$?; if [ $$rc -ne 0 ] && [ $$rc -ne 5 ]; then failed="$$failed $$variant"; fi; \
	  $(PY) tools/tolerance_margins.py $(NUMERICS_DIR)/$$variant --top 20; \
	done; \
	if [ -n "$$failed" ]; then echo "make test-numerics: failures under:$$failed"; exit 1; fi

# Stage I on an experiment config (default: the CPU-sized synthetic demo, whose data `demo-data` renders).
# The workdir defaults to the one `make demo` uses, so the two share checkpoints.
CONFIG  ?= experiments/synth_demo.py
SPLIT   ?= test
WORKDIR ?= $(DEMO_OUT)/$(notdir $(basename $(CONFIG)))
EVAL_ARGS ?=

demo-data: install
	$(VENV)/bin/dreamnav demo --out $(DEMO_OUT) $(DEMO_FLAGS) --data-only

train-coarse: demo-data
	$(VENV)/bin/dreamnav train-coarse --config $(CONFIG) --workdir $(WORKDIR)

eval-coarse: install
	$(VENV)/bin/dreamnav eval-coarse --config $(CONFIG) --split $(SPLIT) --workdir $(WORKDIR) $(EVAL_ARGS)

# Stage II on the demo data: the autoencoder, then the world model's two phases, then its fidelity report.
VAE_CONFIG   ?= experiments/synth_vae.py
WORLD_CONFIG ?= experiments/synth_world_finetune.py
WORLD_PRETRAIN_CONFIG ?= experiments/synth_world_pretrain.py

train-vae: demo-data
	$(VENV)/bin/dreamnav train-vae --config $(VAE_CONFIG) --workdir $(DEMO_OUT)/$(notdir $(basename $(VAE_CONFIG)))

train-world: train-vae
	$(VENV)/bin/dreamnav train-world --config $(WORLD_PRETRAIN_CONFIG) --workdir $(DEMO_OUT)/$(notdir $(basename $(WORLD_PRETRAIN_CONFIG)))
	$(VENV)/bin/dreamnav train-world --config $(WORLD_CONFIG) --workdir $(DEMO_OUT)/$(notdir $(basename $(WORLD_CONFIG)))

# The learned verifier (a scorer past the paper) on the demo data; refine-eval's verify/... methods read it.
VERIFIER_CONFIG ?= experiments/synth_verifier.py

train-verifier: demo-data
	$(VENV)/bin/dreamnav train-verifier --config $(VERIFIER_CONFIG) --workdir $(DEMO_OUT)/$(notdir $(basename $(VERIFIER_CONFIG)))

eval-world: install
	$(VENV)/bin/dreamnav eval-world --config $(WORLD_CONFIG) --workdir $(DEMO_OUT)/$(notdir $(basename $(WORLD_CONFIG))) $(EVAL_ARGS)

# Stage I + Stage II: the demo's Stage I run refined by the world model (each trained first if it is not yet).
REFINE_CONFIG ?= experiments/synth_refine.py

refine-eval: train-world
	$(VENV)/bin/dreamnav train-coarse --config experiments/synth_demo.py --workdir $(DEMO_OUT)/synth_demo
	$(VENV)/bin/dreamnav refine-eval --config $(REFINE_CONFIG) --workdir $(DEMO_OUT)/$(notdir $(basename $(REFINE_CONFIG))) $(EVAL_ARGS)

# Closed-loop servoing on the demo's test campuses (Stage I and the world model trained first if they are not yet).
SERVO_CONFIG ?= experiments/synth_servo.py

servo: refine-eval
	$(VENV)/bin/dreamnav servo --config $(SERVO_CONFIG) --workdir $(DEMO_OUT)/$(notdir $(basename $(SERVO_CONFIG)))

check-data: install
	$(VENV)/bin/dreamnav check-data $(DATA)

clean-demo:
	rm -rf $(DEMO_OUT)
