# The two commands of the README: `make demo` and `make test`. Both set up what is missing.
.PHONY: setup demo test lint

setup:
	@bash .ci/setup

demo: setup
	PYOPENGL_PLATFORM=osmesa .venv/bin/bapcast demo

# -n auto: one pytest-xdist worker per core (the end-to-end tests mostly wait on processes)
test: setup
	PYOPENGL_PLATFORM=osmesa .venv/bin/python -m pytest -q -n auto --durations=15 tests

lint: setup
	.venv/bin/ruff check .
