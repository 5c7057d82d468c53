#!/usr/bin/env bash
# The test command of the README: set up .venv, run the default (CPU, fast) suite.
# Extra arguments go to pytest (e.g. `-m slow` for the slow tests).
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh || exit 1
.venv/bin/python -m ruff check sdk sim devices eval export cli tests || exit 1
# the layers (pyproject.toml [tool.importlinter]): cli > export > eval > devices > sim > edge, no cycles
.venv/bin/lint-imports --no-cache || exit 1
# two workers on 2 cores (pytest-xdist), each test file on one worker (its module fixtures computed once):
# 8 min against 11-13 in one process; ABOT_TEST_WORKERS=0 runs it in one process
.venv/bin/python -m pytest -q -p no:cacheprovider -n "${ABOT_TEST_WORKERS:-auto}" --dist loadfile "$@"
rc=$?
if [ "$rc" -eq 5 ]; then echo "abot-edge: pytest collected no tests - failing" >&2; exit 1; fi
exit "$rc"
