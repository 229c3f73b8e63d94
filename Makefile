# drsc — the two commands a newcomer needs are `make serve` and `make test`.
# Every target installs libtorch first (idempotent, cached in .libtorch/).

CARGO ?= cargo
ARGS ?=

.PHONY: setup build serve test fmt lint bench data default-model guided-model selfdrsc-lite clean-libtorch setup-cuda build-cuda deploy-check

setup:
	@bash scripts/setup-libtorch.sh

build: setup
	$(CARGO) build --release --locked

serve: build
	./target/release/drsc serve $(ARGS)

test: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --locked --all-targets -- -D warnings
	RUSTDOCFLAGS="-D warnings" $(CARGO) doc --locked --no-deps --lib
	$(CARGO) test --locked
	@DRSC_DEPLOY_CHECK_REQUIRE_BINARY=1 bash deploy/check/run.sh

bench: build
	./target/release/drsc bench $(ARGS)

# Photos (Debian gnome-backgrounds, scikit-image samples) and a synthetic training set in .data/.
data: build
	bash scripts/fetch-photos.sh
	./target/release/drsc synth --images .data/photos --out .data/synth $(ARGS)

# Retrains the embedded default model from scratch (models/README.md; about 1.5 h on 2 cores).
default-model: setup
	bash scripts/train-default-model.sh

# Trains the geometry-guided corrector (models/guided.md; about 40 min on 2 cores).
guided-model: setup
	bash scripts/train-guided-model.sh

# Trains the lite SelfDRSC network: warm-up, stage 1, stage 2 (models/selfdrsc-lite.md; about
# 55 min on 2 cores).
selfdrsc-lite: setup
	bash scripts/train-selfdrsc-lite.sh

fmt:
	$(CARGO) fmt --all

clean-libtorch:
	rm -rf .libtorch

# CUDA build (deploy/Dockerfile.cuda runs this): the full CUDA libtorch from PyPI in
# .libtorch-cuda/ (about 4 GB), its own target dir so the CPU build stays cached.
# The binary is target/cuda/release/drsc.
setup-cuda:
	@bash scripts/setup-libtorch-cuda.sh

build-cuda: setup-cuda
	LIBTORCH=$$(bash scripts/setup-libtorch-cuda.sh --print-libtorch) CARGO_TARGET_DIR=target/cuda \
	  $(CARGO) build --release --locked --features cuda

# Validates deploy/ (Dockerfiles, compose, Kubernetes, Prometheus, Grafana) without a Docker
# engine or a cluster; `make test` runs it. Tools are installed into .deploy-tools/.
deploy-check:
	@bash deploy/check/run.sh
