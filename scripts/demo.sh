#!/usr/bin/env bash
# The main job on the built-in defaults, as `make demo` runs it: build the tiny dataset from
# the built-in catalog, validate and inspect it, train the tiny P policy, and run the
# closed-loop benchmark for it and for the oracle; then the shipped CPU-trained policy
# (policies/, made by `cnstrain chain recipes/chains/cpu-P-wide1-plane.toml`) on a
# few near episodes beside the oracle. Everything lands under $DEMO (default demo/).
set -euo pipefail
BIN=${BIN:-.venv/bin}
DEMO=${DEMO:-demo}
DATA=$DEMO/data/tiny
RUN=$DEMO/runs/tiny-P

step() { printf '\n== %s\n' "$*"; }

step "1/6 dataset: cnsdata generate recipes/data/tiny.toml --out $DATA"
"$BIN/cnsdata" generate recipes/data/tiny.toml --out "$DATA" --workers 2

step "2/6 check it: cnsdata validate $DATA"
"$BIN/cnsdata" validate "$DATA"

step "3/6 look at it: cnsdata inspect $DATA --out $DEMO/reports/tiny"
"$BIN/cnsdata" inspect "$DATA" --out "$DEMO/reports/tiny"

step "4/6 train: cnstrain fit recipes/train/tiny-P.toml --run-dir $RUN"
"$BIN/cnstrain" fit recipes/train/tiny-P.toml --run-dir "$RUN" --set "data.sources=[{path=\"$DATA\"}]" --no-progress

BENCH=manifests/benchmarks/sim-v1-default.json
step "5/6 closed loop: cnstrain eval on 4 episodes of $BENCH (the demo policy, then the PBVS oracle)"
"$BIN/cnstrain" eval --policy "$RUN" --bench "$BENCH" --episodes 4 --max-steps 300 --out "$DEMO/eval/tiny-P" --no-progress
"$BIN/cnstrain" eval --policy pbvs-oracle --bench "$BENCH" --episodes 4 --max-steps 300 --out "$DEMO/eval/pbvs-oracle" --no-progress

SHIPPED=policies/cpu-P-wide1-plane
NEAR=manifests/benchmarks/sim-v1-near.json
step "6/6 the shipped policy (with the quarter-turn search, the polishes, the Kalman smoothing and the confidence gate its card holds): cnstrain eval --policy $SHIPPED on 10 episodes of $NEAR, then the PBVS oracle"
"$BIN/cnstrain" eval --policy "$SHIPPED" --bench "$NEAR" --episodes 10 --out "$DEMO/eval/shipped-near" --no-progress --label shipped
"$BIN/cnstrain" eval --policy pbvs-oracle --bench "$NEAR" --episodes 10 --out "$DEMO/eval/pbvs-oracle-near" --no-progress
"$BIN/python" - "$DEMO/eval/shipped-near" "$DEMO/eval/pbvs-oracle-near" <<'PY'
import json, sys
for d in sys.argv[1:]:
    r = json.load(open(f"{d}/results.json"))
    s = r["summary"]
    print(f"  {r['label']:<12s} SR {s['successes']}/{s['episodes']} on {r['bench']['name']} (first {s['episodes']} episodes)")
PY

printf '\nDone. Results:\n'
printf '  dataset          %s (report: %s)\n' "$DATA" "$DEMO/reports/tiny"
printf '  training run     %s (metrics.jsonl, plots/loss.png, checkpoints/)\n' "$RUN"
printf '  closed-loop eval %s/eval/tiny-P/results.md and %s/eval/pbvs-oracle/results.md\n' "$DEMO" "$DEMO"
printf '  shipped policy   %s/eval/shipped-near/results.md (per-step diagnostics: diagnostics.png)\n' "$DEMO"
exit 0
