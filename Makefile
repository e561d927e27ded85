# Two commands on a fresh machine: `make demo` and `make test`. Each creates .venv when missing.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test lint bench experiments montecarlo realtime-check bags clean netns-tools

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || python3 -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/sightline demo

test: $(STAMP) netns-tools
	$(BIN)/python -m pytest -q

# The network-namespace tests inject loss with nftables (netdev ingress). Best effort: as root with apt,
# install it when missing; otherwise those tests skip with the reason.
netns-tools:
	@if [ "$$(id -u)" = 0 ] && ! command -v nft >/dev/null 2>&1 && command -v apt-get >/dev/null 2>&1; then \
	  timeout 300 sh -c 'apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nftables' >/dev/null 2>&1 \
	  || echo "nftables not installed: the netns loss/delay tests will skip"; fi

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

experiments: $(STAMP)
	$(BIN)/sightline experiments

# the Monte Carlo of docs/results/montecarlo.md: every paper scenario x {hierarchical, mpc} x 10 seeds
montecarlo: $(STAMP)
	$(BIN)/sightline experiments --seeds 10 --jobs 2 -o docs/results

# realtime, rendered, three-static, hierarchical, three runs in a row (tests/common/app/test_realtime_convergence.py)
realtime-check: $(STAMP)
	for i in 1 2 3; do uptime; $(BIN)/python -m pytest -q -p no:cacheprovider tests/common/app/test_realtime_convergence.py || exit 1; done

bags: $(STAMP)
	$(BIN)/sightline bags regenerate

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
