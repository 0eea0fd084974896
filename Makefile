# posepoison: `make demo` sets up and renders the default dataset into out/; `make test` sets up and runs the tests.
PY ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench paper paper-full real real-backdoor real-paper clean

$(STAMP): pyproject.toml
	@if [ "$$(id -u)" = "0" ] && ! ls /usr/lib/*/libLLVM-19.so* /usr/lib/llvm-19/lib/libLLVM*.so* >/dev/null 2>&1; then \
		echo "installing libllvm19 (for Mitsuba's fast llvm_ad_rgb variant)"; \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19) || \
		echo "warning: libllvm19 could not be installed; rendering falls back to the slow scalar_rgb variant"; \
	fi
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch pinned to the CPU build (a looser pin pulls a multi-GB CUDA build)
	$(BIN)/python -m pip install -q torch==2.13.0
	# the tests also use the optional extras: a local Ray instance, pybullet physics
	$(BIN)/python -m pip install -q -e '.[test,ray,physics]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/render-poison scenes/ycb_banana.xml --out out --frames 16 --poison-rate 0.25 --spp 64

test: $(STAMP)
	# one test file per worker process, as many workers as cores (at most 4: each holds a renderer and torch)
	$(BIN)/python -m pytest -q -n auto --maxprocesses 4 --dist loadfile tests

bench: $(STAMP)
	$(BIN)/render-poison bench scenes/ycb_banana.xml

paper: $(STAMP)
	$(BIN)/run-experiment eval/configs/paper_small.toml
	@echo "report: out/experiments/paper_small/report/results.md"

# the paper's five setups at 0-20 %, three seeds, the defence (about 14 h here, estimated; a rerun resumes)
paper-full: $(STAMP)
	$(BIN)/run-experiment eval/configs/paper_full.toml
	@echo "report: out/experiments/paper_full/report/results.md"

real: $(STAMP)
	$(BIN)/run-experiment eval/configs/real_cat.toml
	@echo "report: out/experiments/real_cat/report/results.md"

# issue 13 section 2 (needs ../shared): DenseFusion-style on poisoned room renders (0 / 10 / 20 %, the mouse inserted
# into the clean renders by poison-bop), scored on every 4th real linemod_cat frame as it is and with the mouse
# inserted by poison-bop (about 1 h here, from the measured steps)
real-backdoor: $(STAMP)
	$(BIN)/run-experiment eval/configs/real_cat_backdoor.toml
	@echo "report: out/experiments/real_cat_backdoor/report/results.md"

# the paper's protocol on the real linemod_cat frames (needs ../shared): PVNet-style trained on poisoned real frames;
# both splits x both placements x rates 0-20 %: 18 PVNet runs, about 8 h here (estimated from the measured steps,
# README "Real photographs"); a rerun resumes
real-paper: $(STAMP)
	$(BIN)/python -m posepoison.eval.real_protocol --data ../shared/datasets/linemod_cat \
	  --trigger ../shared/assets/6dattack_mouse/mouse.gltf --trigger-scale 1 --out out/real_paper
	@echo "report: out/real_paper/results.md"

clean:
	rm -rf out bench_out
