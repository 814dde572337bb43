#!/usr/bin/env bash
# Equal-budget comparison of the two backbones (issue 4: "choose the default by measured sample
# quality"): the same data, steps, batch and seed for unet1d and unet2d, then the same
# held-out evaluation. Usage: scripts/compare_archs.sh [STEPS] (default 1500).
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-1500}
BIN=.venv/bin/trajdiffuser
for ARCH in unet1d unet2d; do
  OUT=data/models/cmp-$ARCH-$STEPS
  $BIN train --data data/paper-seed1 --out "$OUT" --arch "$ARCH" --batch 50 --steps "$STEPS" --seed 0 \
       $(test -f "$OUT/train_state.json" && echo --resume) --json > "$OUT.train.json"
  $BIN evaluate samples --data data/heldout-seed2 --model "$OUT" --problems 10 --samples 5 \
       --out "$OUT-eval" --json > "$OUT.eval.json"
  $BIN bench sample --model "$OUT" --no-ddpm --json > "$OUT.speed.json"
done
