#!/usr/bin/env bash
# The default model's recipe (recipes/default.toml; models/MODEL_CARD.md,
# docs/training.md), one resumable command: run it again and it continues
# where it stopped. DATA: the real excerpts (default ../shared/data/real);
# THREADS (default 1) per training step; OUT (default out/train_default).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/env.sh
exec .venv/bin/abot-edge recipe recipes/default.toml --out "${OUT:-out/train_default}" \
  --set data="${DATA:-../shared/data/real}" --threads "${THREADS:-1}"
