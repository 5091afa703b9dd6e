# The two commands of the README: `make demo` and `make test`. Both set up what is missing.
.PHONY: setup demo test lint

setup:
	@bash .ci/setup

demo: setup
	PYOPENGL_PLATFORM=osmesa .venv/bin/bapcast demo

test: setup
	PYOPENGL_PLATFORM=osmesa .venv/bin/python -m pytest -q --durations=15 tests

lint: setup
	.venv/bin/ruff check .
