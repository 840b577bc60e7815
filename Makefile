.PHONY: test test-fast lint format benchmark

test:
	python -m pytest

test-fast:
	python -m pytest -m "not slow"

lint:
	ruff check sb3_maddpgk wrappers zoo tests

format:
	ruff format sb3_maddpgk wrappers zoo tests

benchmark:
	python -m zoo.benchmark.adapter
	python -m zoo.benchmark.neighbors
