# TrajDiffuser -- the README's two set-up commands are `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
PIP_FLAGS := --disable-pip-version-check -q

.PHONY: install demo test test-fast bench dataset model held-model drag-model clean

# The shipped models, reproduced from scratch (hours on this 2-core CPU; every step resumes):
# the model whose image holds its states (models/drawn, MODEL_DIR) and its student, then the
# default fine-tuned from it (`held-model`, models/default).
DATA       := data/paper-seed1
BASE_DIR   := data/models/unet1d-seed1
LOWNOISE_DIR := data/models/unet1d-seed1-lownoise
CHAIN_DIR  := data/models/unet1d-seed1-chain
GUIDED_DIR := data/models/unet1d-seed1-guided
GUIDED2_DIR := data/models/unet1d-seed1-guided2
GUIDED3_DIR := data/models/unet1d-seed1-guided3
GUIDED4_DIR := data/models/unet1d-seed1-guided4
OMEGA_DIR  := data/models/unet1d-seed1-omega
MODEL_DIR  := data/models/unet1d-seed1-omega2
# --scaler-from keeps the scaled space the shipped drag model was trained in (fitted on the first
# seed-1 dataset), so a retrained default still composes with it.
TRAIN_ARGS := --arch unet1d --batch 100 --steps 14000 --seed 0 --scaler-from src/trajdiffuser/models/drawn
# then a fine-tune in which the denoised estimate below step 200 (where DDIM takes its last
# ones) also pays its dynamics defect, the first interval 5-fold (~26 min; docs/journal.md)
FINETUNE_ARGS := --physics 0.3 --physics-t-max 200 --physics-first-interval 5 --steps 8000 --lr 2e-4 --batch 100 --seed 3
# then one more in which the samples of the default DDIM's last 3 steps, run from noised examples
# and differentiated through, pay their defect too (~30-35 min; docs/journal.md, session 15)
CHAIN_ARGS := --physics 0.3 --physics-t-max 200 --physics-first-interval 5 --physics-chain 1 --steps 4000 --lr 2e-4 --batch 100 --seed 4
# then four more with those steps guided as the draws are (--physics-chain-guidance 1), the
# second to fourth at a quarter of the learning rate, the third and fourth with the first
# interval 10- and 20-fold (~25 min each; docs/journal.md, session 16)
GUIDED_ARGS := --physics 0.3 --physics-t-max 200 --physics-first-interval 5 --physics-chain 1 \
	--physics-chain-guidance 1 --steps 1500 --lr 2e-4 --batch 100 --seed 6
GUIDED2_ARGS := --physics 0.3 --physics-t-max 200 --physics-first-interval 5 --physics-chain 1 \
	--physics-chain-guidance 1 --steps 1500 --lr 5e-5 --batch 100 --seed 8
GUIDED3_ARGS := --physics 0.3 --physics-t-max 200 --physics-first-interval 10 --physics-chain 1 \
	--physics-chain-guidance 1 --steps 1500 --lr 5e-5 --batch 100 --seed 10
GUIDED4_ARGS := --physics 0.3 --physics-t-max 200 --physics-first-interval 20 --physics-chain 1 \
	--physics-chain-guidance 1 --steps 1500 --lr 5e-5 --batch 100 --seed 11
# then the angular rate as the integral of the thrust's torque (--omega-from-torque: omega after
# node 0 is derived, no longer drawn), 3,000 steps at lr 2e-4, and once more from there (~40 min
# each; docs/journal.md, session 17)
OMEGA_ARGS := --omega-from-torque --physics 0.3 --physics-t-max 200 --physics-first-interval 20 \
	--physics-chain 1 --physics-chain-guidance 1 --steps 3000 --lr 2e-4 --batch 100 --seed 13
OMEGA2_ARGS := --physics 0.3 --physics-t-max 200 --physics-first-interval 20 --physics-chain 1 \
	--physics-chain-guidance 1 --steps 3000 --lr 2e-4 --batch 100 --seed 15
# Its one-step distilled sampler (land's warm starts): teacher pairs ~8 min, training ~1 h;
# then fine-tunes in which the student's samples also pay their dynamics defects (~20 min),
# and then, in three rounds of ~22 min with a growing defect weight, also their distance to
# the optimizer's solutions of the training problems; a fifth round adds problems from the corner
# of the paper's box at its widest bounds (T_max ~10, 90 deg gimbal, m_dry ~0.1, T_min ~0.01),
# which the training set rarely reaches, a sixth weights t_f, and a seventh the optimum's t_f
# (the shipped student is OPT6's of the energy model of 2026-12-14/15, on today's
# data/paper-seed1: it carries that model's scaled space and draws in it; this target distills
# the current model's own; README).
DISTILL_ARGS := --steps 20000 --batch 256 --seed 0
PHYSICS_ARGS := --physics 0.1 --steps 6000 --batch 256 --lr 1e-4 --seed 0
OPT1_ARGS    := --physics 1 --optimum-weight 1 --steps 6000 --batch 256 --lr 3e-4 --seed 0
OPT2_ARGS    := --physics 3 --optimum-weight 2 --steps 8000 --batch 256 --lr 2e-4 --seed 0
OPT3_ARGS    := --physics 10 --optimum-weight 3 --steps 8000 --batch 256 --lr 2e-4 --seed 0
CORNER_DATA  := data/corner-seed8
OPT4_ARGS    := --extra-data $(CORNER_DATA) --physics 10 --optimum-weight 3 --steps 6000 --batch 256 --lr 2e-4 --seed 0
# and a last one with the t_f row 5-fold (the student's t_f had stayed 2-3 % long; ~18 min)
OPT5_ARGS    := --extra-data $(CORNER_DATA) --physics 10 --optimum-weight 3 --t-f-weight 5 --steps 3000 --batch 256 --lr 1e-4 --seed 0
# and one with the t_f row 20-fold in the MSE to the optimum only (the teacher's t_f is the less
# accurate one; the student's t_f error is a spread, not a bias, after OPT5; ~15 min)
OPT6_ARGS    := --extra-data $(CORNER_DATA) --physics 10 --optimum-weight 3 --optimum-t-f-weight 20 --steps 3000 --batch 256 --lr 1e-4 --seed 0
# one training step of the energy model: $(call train_from,FROM,TO,ARGS[,DATA]), resumed when a run exists
train_from = $(VENV)/bin/trajdiffuser train --data $(or $(4),$(DATA)) --out $(2) --init-from $(1) $(3) \
	$$(test -f $(2)/train_state.json && echo --resume)
# one fine-tune: $(call finetune,FROM,TO,ARGS), resumed when a run exists
finetune = $(VENV)/bin/trajdiffuser distill --data $(DATA) --model $(MODEL_DIR) --init-from $(MODEL_DIR)/$(1) \
	--out $(MODEL_DIR)/$(2) $(3) $$(test -f $(MODEL_DIR)/$(2)/train_state.json && echo --resume)
# The default model ("held"; docs/journal.md, sessions 20-24): from the drawn-states network,
# the states simulated from the thrust (--states-from-thrust) and t_f drawn down to diffusion
# step 400 and held below it (--t-f-held-below), then the physics terms 3-fold, then the chain
# term over every DDIM step below the hold (--physics-chain-steps 6: 354 ... 0), then t_f's
# energy from a regression head (--t-f-head: its fit and one step, then 1,000 steps as the
# third); ~30 + ~25 + ~35 + ~2 + ~37 min on this CPU, each step resumes. The first two steps
# were trained on the first 8,279 problems of the seed-1 store, the others on its first 9,106
# (generation was stopped there in sessions 22 and 23; the same problems as `generate --n N
# --seed 1`).
HELD_DATA    := data/paper-seed1-first8279
HELD3_DATA   := data/paper-seed1-first9106
HELD_FROM    := src/trajdiffuser/models/drawn
HELD_PHYSICS := --physics-t-max 200 --physics-chain 1 --physics-chain-guidance 1 --batch 100
HELD1_DIR := data/models/held-1
HELD2_DIR := data/models/held-2
HELD_DIR  := data/models/held
HEAD0_DIR := data/models/held-head0
HEAD_DIR  := data/models/held-head
HELD1_ARGS := --states-from-thrust --t-f-held-below 400 --t-f-weight 5 --physics 1 --steps 1500 --lr 2e-4 --seed 2201
HELD2_ARGS := --t-f-weight 5 --physics 3 --steps 1000 --lr 1e-4 --seed 2202
HELD3_ARGS := --physics-chain-steps 6 --t-f-weight 5 --physics 3 --steps 1000 --lr 1e-4 --seed 2304
HEAD0_ARGS := --t-f-head --steps 1 --batch 100 --lr 1e-4 --seed 2401
HEAD_ARGS  := --physics-chain-steps 6 --t-f-weight 5 --physics 3 --steps 1000 --lr 1e-4 --seed 2402

# The shipped 3-DoF drag model (for --compose product:drag): minutes; trained in the shipped
# model's scaled space (train's --scaler-from defaults to it).
DRAG_DATA      := data/drag-seed1
DRAG_MODEL_DIR := data/models/drag-seed1
DRAG_ARGS      := --batch 100 --steps 6000 --seed 0

install: $(STAMP)

# Re-installs when the dependency list, the pinned versions or the compiled kernels change.
$(STAMP): pyproject.toml constraints.txt src/trajdiffuser/optimizer/kernels.py
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install $(PIP_FLAGS) -c constraints.txt -e '.[test,cluster,solvers]'
	@# the discretization kernels compiled ahead of time (~10-20 s; optimizer/aot.py): a process
	@# then starts without numba. A failed build says so and the numba JIT is used instead.
	$(PY) -c "import sys; from trajdiffuser.optimizer.aot import main; sys.exit(main())"
	@touch $(STAMP)

demo: install
	$(VENV)/bin/trajdiffuser demo --out out/demo --overwrite

test: install
	$(PY) -m pytest -q

# The edit-test loop (~2 min on 2 idle cores): everything but the end-to-end checks marked
# @pytest.mark.slow, which `make test` (and CI, .ci/run) still runs.
test-fast: install
	$(PY) -m pytest -q -m "not slow"

bench: install
	$(VENV)/bin/trajdiffuser bench solve --n 50 --seed 0

dataset: install
	$(VENV)/bin/trajdiffuser generate --n 20000 --seed 1 --out $(DATA) --workers 2

model: dataset
	$(VENV)/bin/trajdiffuser train --data $(DATA) --out $(BASE_DIR) $(TRAIN_ARGS) \
		$$(test -f $(BASE_DIR)/train_state.json && echo --resume)
	$(call train_from,$(BASE_DIR),$(LOWNOISE_DIR),$(FINETUNE_ARGS))
	$(call train_from,$(LOWNOISE_DIR),$(CHAIN_DIR),$(CHAIN_ARGS))
	$(call train_from,$(CHAIN_DIR),$(GUIDED_DIR),$(GUIDED_ARGS))
	$(call train_from,$(GUIDED_DIR),$(GUIDED2_DIR),$(GUIDED2_ARGS))
	$(call train_from,$(GUIDED2_DIR),$(GUIDED3_DIR),$(GUIDED3_ARGS))
	$(call train_from,$(GUIDED3_DIR),$(GUIDED4_DIR),$(GUIDED4_ARGS))
	$(call train_from,$(GUIDED4_DIR),$(OMEGA_DIR),$(OMEGA_ARGS))
	$(call train_from,$(OMEGA_DIR),$(MODEL_DIR),$(OMEGA2_ARGS))
	cp $(MODEL_DIR)/model.json $(MODEL_DIR)/model.safetensors src/trajdiffuser/models/drawn/
	$(VENV)/bin/trajdiffuser distill --data $(DATA) --model $(MODEL_DIR) $(DISTILL_ARGS) \
		$$(test -f $(MODEL_DIR)/distilled/train_state.json && echo --resume)
	$(call finetune,distilled,distilled-physics,$(PHYSICS_ARGS))
	$(call finetune,distilled-physics,distilled-opt1,$(OPT1_ARGS))
	$(call finetune,distilled-opt1,distilled-opt2,$(OPT2_ARGS))
	$(call finetune,distilled-opt2,distilled-opt3,$(OPT3_ARGS))
	$(VENV)/bin/trajdiffuser generate --n 4000 --seed 8 --out $(CORNER_DATA) --workers 2 \
		--distribution configs/widest-bound-corner.json
	$(call finetune,distilled-opt3,distilled-opt4,$(OPT4_ARGS))
	$(call finetune,distilled-opt4,distilled-opt5,$(OPT5_ARGS))
	$(call finetune,distilled-opt5,distilled-opt6,$(OPT6_ARGS))
	mkdir -p src/trajdiffuser/models/default/distilled
	cp $(MODEL_DIR)/distilled-opt6/student.json $(MODEL_DIR)/distilled-opt6/student.safetensors \
		src/trajdiffuser/models/default/distilled/
	$(MAKE) held-model HELD_FROM=$(MODEL_DIR)

held-model: install
	$(VENV)/bin/trajdiffuser generate --n 8279 --seed 1 --out $(HELD_DATA) --workers 2
	$(VENV)/bin/trajdiffuser generate --n 9106 --seed 1 --out $(HELD3_DATA) --workers 2
	$(call train_from,$(HELD_FROM),$(HELD1_DIR),$(HELD1_ARGS) $(HELD_PHYSICS),$(HELD_DATA))
	$(call train_from,$(HELD1_DIR),$(HELD2_DIR),$(HELD2_ARGS) $(HELD_PHYSICS),$(HELD_DATA))
	$(call train_from,$(HELD2_DIR),$(HELD_DIR),$(HELD3_ARGS) $(HELD_PHYSICS),$(HELD3_DATA))
	$(call train_from,$(HELD_DIR),$(HEAD0_DIR),$(HEAD0_ARGS),$(HELD3_DATA))
	$(call train_from,$(HEAD0_DIR),$(HEAD_DIR),$(HEAD_ARGS) $(HELD_PHYSICS),$(HELD3_DATA))
	cp $(HEAD_DIR)/model.json $(HEAD_DIR)/model.safetensors src/trajdiffuser/models/default/

drag-model: install
	$(VENV)/bin/trajdiffuser generate --dynamics drag3dof --n 20000 --seed 1 --out $(DRAG_DATA) --workers 2
	$(VENV)/bin/trajdiffuser train --data $(DRAG_DATA) --out $(DRAG_MODEL_DIR) $(DRAG_ARGS) \
		$$(test -f $(DRAG_MODEL_DIR)/train_state.json && echo --resume)
	mkdir -p src/trajdiffuser/models/drag
	cp $(DRAG_MODEL_DIR)/model.json $(DRAG_MODEL_DIR)/model.safetensors src/trajdiffuser/models/drag/

clean:
	rm -rf $(VENV) out .pytest_cache
