# drsc — the two commands a newcomer needs are `make serve` and `make test`.
# Every target installs libtorch first (idempotent, cached in .libtorch/).

CARGO ?= cargo
ARGS ?=

.PHONY: setup build serve test fmt lint bench data clean-libtorch

setup:
	@bash scripts/setup-libtorch.sh

build: setup
	$(CARGO) build --release --locked

serve: build
	./target/release/drsc serve $(ARGS)

test: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --locked --all-targets -- -D warnings
	$(CARGO) test --locked

bench: build
	./target/release/drsc bench $(ARGS)

# Photos (Debian gnome-backgrounds, scikit-image samples) and a synthetic training set in .data/.
data: build
	bash scripts/fetch-photos.sh
	./target/release/drsc synth --images .data/photos --out .data/synth $(ARGS)

fmt:
	$(CARGO) fmt --all

clean-libtorch:
	rm -rf .libtorch
