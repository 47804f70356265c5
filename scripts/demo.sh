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
"$BIN/cnstrain" fit recipes/train/tiny-P.toml --run-dir "$RUN" --set "data.sources=[{path=\"$DATA\"}]" --no-progress

BENCH=manifests/benchmarks/sim-v1-default.json
step "5/5 closed loop: cnstrain eval on 4 episodes of $BENCH (the demo policy, then the PBVS oracle)"
"$BIN/cnstrain" eval --policy "$RUN" --bench "$BENCH" --episodes 4 --max-steps 300 --out "$DEMO/eval/tiny-P" --no-progress
"$BIN/cnstrain" eval --policy pbvs-oracle --bench "$BENCH" --episodes 4 --max-steps 300 --out "$DEMO/eval/pbvs-oracle" --no-progress

printf '\nDone. Results:\n'
printf '  dataset          %s (report: %s)\n' "$DATA" "$DEMO/reports/tiny"
printf '  training run     %s (metrics.jsonl, plots/loss.png, checkpoints/)\n' "$RUN"
printf '  closed-loop eval %s/eval/tiny-P/results.md and %s/eval/pbvs-oracle/results.md\n' "$DEMO" "$DEMO"
exit 0
