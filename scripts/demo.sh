#!/usr/bin/env bash
# The main job on the built-in defaults, as `make demo` runs it: build the tiny dataset from
# the built-in catalog, validate and inspect it, train the tiny P policy, and run the
# closed-loop benchmark for it and for the oracle. Everything lands under $DEMO (default demo/).
set -euo pipefail
BIN=${BIN:-.venv/bin}
DEMO=${DEMO:-demo}
DATA=$DEMO/data/tiny
RUN=$DEMO/runs/tiny-P

step() { printf '\n== %s\n' "$*"; }

step "1/5 dataset: cnsdata generate recipes/data/tiny.toml --out $DATA"
"$BIN/cnsdata" generate recipes/data/tiny.toml --out "$DATA" --workers 2

step "2/5 check it: cnsdata validate $DATA"
"$BIN/cnsdata" validate "$DATA"

step "3/5 look at it: cnsdata inspect $DATA --out $DEMO/reports/tiny"
"$BIN/cnsdata" inspect "$DATA" --out "$DEMO/reports/tiny"

step "4/5 train: cnstrain fit recipes/train/tiny-P.toml --run-dir $RUN"
"$BIN/cnstrain" fit recipes/train/tiny-P.toml --run-dir "$RUN" --set "data.sources=[{path=\"$DATA\"}]"

if [ -f cnstrain/evaluate/__init__.py ]; then
  step "5/5 closed loop: cnstrain eval (the trained policy and the PBVS oracle)"
  "$BIN/cnstrain" eval --policy "$RUN" --bench recipes/bench/demo.toml --out "$DEMO/eval/tiny-P"
  "$BIN/cnstrain" eval --policy pbvs-oracle --bench recipes/bench/demo.toml --out "$DEMO/eval/pbvs-oracle"
fi

printf '\nDone. Results:\n'
printf '  dataset          %s (report: %s)\n' "$DATA" "$DEMO/reports/tiny"
printf '  training run     %s (metrics.jsonl, plots/loss.png, checkpoints/)\n' "$RUN"
[ -d "$DEMO/eval" ] && printf '  closed-loop eval %s/eval/*/results.md\n' "$DEMO"
exit 0
