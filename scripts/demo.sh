#!/usr/bin/env bash
# The main job of the README: set up .venv, then `abot-edge demo`.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
exec .venv/bin/abot-edge demo "$@"
