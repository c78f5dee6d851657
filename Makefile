# Two entry points (see README): `make run` (main job on the embedded default) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DATA ?= data/tiny
RUN ?= runs/quickstart

.PHONY: install run test test-learning test-faults test-slurm test-all clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch pinned to the CPU build first so nothing later pulls a CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# Main job on the embedded default: tiny procedural data (resumable: skipped once complete), then the distributed
# run on this machine (router, learner, 2 sim workers, evaluator as processes over Zenoh; ~5 min on 2 cores) and
# the final evaluation table (clean and each attacked environment). Re-running continues/finishes the same run.
# AVN (the paper's undefended agent) by default: it learns within minutes here and the final table shows it collapse
# under the sound attackers. SAAVN:PVC learns later (its learner update is ~3x slower and it sits at SR 0 for ~100 k
# steps): `make run VARIANT=saavn:PVC STEPS=150000 RUN=runs/quickstart-pvc` (about 15 minutes on 2 cores).
VARIANT ?= avn
STEPS ?= 100000
# the evaluator scores the validation split (8 episodes per env) every EVAL_EVERY versions, not every 5: on 2 cores
# its rollouts took half the CPU from training
EVAL_EVERY ?= 100
run: $(STAMP)
	$(BIN)/saavn data make --preset tiny --out $(DATA)
	$(BIN)/saavn up --preset tiny --variant $(VARIANT) --workers 2 --steps $(STEPS) --data-root $(DATA) --out $(RUN) \
	  --eval-every $(EVAL_EVERY) --resume

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q -m "not slow and not learning and not faults and not compose and not browser and not slurm and not swarm" tests

# bounded learning regression checks (AVN on a fresh tiny tree, ~3 min on one core; the shipped tiny and held-out
# checkpoints re-scored on fresh trees against docs/results.md's cells, ~6 min)
test-learning: $(STAMP)
	$(BIN)/python -m pytest -q -m learning tests

# fault injection with real processes (kill -9, restarts; ~20 minutes, 10 of them the soak's fixed window; run by
# .ci/run, which passes FAULTS="faults and not soak" and runs the soak beside the Docker stage)
FAULTS ?= faults
test-faults: $(STAMP)
	$(BIN)/python -m pytest -q -rs -m "$(FAULTS)" tests

# deploy/slurm/saavn.sbatch on a single-host Slurm started here (root; munge + slurm-wlm; run by .ci/run)
test-slurm: $(STAMP)
	$(BIN)/python -m pytest -q -rs -m slurm tests

test-all: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q tests

clean:
	rm -rf $(VENV) data runs
