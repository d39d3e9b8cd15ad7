#!/usr/bin/env bash
# Choose evaluation settings on episodes that are not the reported ones, then report the chosen one.
#   bash benchmarks/eval_settings.sh RUN [SELECT_EPISODES] [REPORT_EPISODES]
# Each variant (VARIANTS, one evaluate.py argument string per line; the first is the baseline) runs on
# SELECT_EPISODES (200) episodes drawn with --seed 1, all side by side on the card (memory split evenly). The
# variant with the highest success there, ties to the earlier line, is then evaluated on REPORT_EPISODES (500)
# episodes with --seed 0, the episodes aloha_train_eval.sh reports. So the reported number never picked its own
# settings. EXTRA adds evaluate.py arguments to every run (e.g. EXTRA="--task aloha_insertion").
# Writes $OUT/select_<i>.json per variant, $OUT/chosen.txt and $OUT/report.json.
set -uo pipefail
RUN=${1:?usage: eval_settings.sh RUN [SELECT_EPISODES] [REPORT_EPISODES]}; SELECT=${2:-200}; REPORT=${3:-500}
OUT=${OUT:-/tmp/eval_settings}
VARIANTS=${VARIANTS:-"--ensemble-m 0.01
--ensemble-m 0.1
--ensemble-m 0.0
--ddim-steps 20"}
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1 XLA_PYTHON_CLIENT_PREALLOCATE=false
mapfile -t variants <<< "$VARIANTS"
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-$(python3 -c "print(round(0.9 / ${#variants[@]}, 3))")}
for i in "${!variants[@]}"; do
  # shellcheck disable=SC2086  # a variant is several arguments
  python evaluate.py --checkpoint "$RUN" --episodes "$SELECT" --seed 1 --videos 0 ${variants[$i]} ${EXTRA:-} \
    --out "$OUT/select_$i" > "$OUT/select_$i.txt" 2>&1 &
done
wait
best=$(python3 - "$OUT" "${#variants[@]}" <<'EOF'
import json, sys
out, n = sys.argv[1], int(sys.argv[2])
success = []
for i in range(n):
    try:
        success.append(json.load(open(f"{out}/select_{i}/report.json"))["summary"]["mean"])
    except (OSError, KeyError, ValueError):
        success.append(-1.0)  # a variant that failed is never chosen
print(max(range(n), key=lambda i: (success[i], -i)))
for i, s in enumerate(success):
    print(f"variant {i}: success {s:.3f} on the selection episodes", file=sys.stderr)
EOF
)
for i in "${!variants[@]}"; do cp "$OUT/select_$i/report.json" "$OUT/select_$i.json" 2>/dev/null; done
echo "chosen: variant $best (${variants[$best]})" | tee "$OUT/chosen.txt"
# shellcheck disable=SC2086
python evaluate.py --checkpoint "$RUN" --episodes "$REPORT" --seed 0 --videos 1 ${variants[$best]} ${EXTRA:-} --out "$OUT/report" \
  2>&1 | grep -v "it/s\|ep/s" | tail -6
cp "$OUT/report/report.json" "$OUT/report.json"
