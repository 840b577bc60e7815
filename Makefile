.PHONY: test test-fast lint format benchmark constraints check-latest

test:
	python -m pytest

test-fast:
	python -m pytest -m "not slow"

lint:
	ruff check sb3_maddpgk wrappers zoo tests

format:
	ruff format sb3_maddpgk wrappers zoo tests

# Through python -m zoo.benchmark, which sets the BLAS thread count before numpy loads.
benchmark:
	python -m zoo.benchmark adapter
	python -m zoo.benchmark neighbors

# Re-resolve the newest versions setup.cfg allows (all extras) and pin them in constraints.txt.
constraints:
	.ci/constraints

# Install the newest allowed versions (no constraints), report drift from constraints.txt, run the fast tests.
check-latest:
	.ci/check-latest
