#!/usr/bin/env bash
# Issue 37, part 3: online RL from the chosen library (pretrained/last.pt, run.sh's `lambda1`) against BC+SAC
# (pretrained/bc.pt, BC seed 0) on the two held-out levels, three RL seeds each, with issue 17's settings
# (LAST: hierarchical SAC over the heads, --target-kl 0.05 --temperature-lr 3e-3, chosen on the validation
# level GoTo; BC+SAC: its defaults), so that the curves stand beside docs/results/rl17_heldout's (the earlier
# two-skill library, and flat SAC from scratch, whose three seeds to 100k are there already).
# Resumable: a run goes on from its rl_state.pt (saved every 2,000 steps); a larger STEPS extends the
# finished runs. Two runs side by side, one thread each:
#   bash docs/results/skills37/rl.sh runs [STEPS]
set -eo pipefail
R="${1:-runs}"
STEPS="${2:-100000}"
L="./last run"
O="$R/rl37"
export OMP_NUM_THREADS=1
mkdir -p "$O"

job() {  # one line of the queue: method level seed
  local method="$1" level="$2" seed="$3" ck extra
  case "$method" in
    last) ck=pretrained/last.pt; extra=(--method hierarchical --target-kl 0.05 --temperature-lr 3e-3) ;;
    bc) ck=pretrained/bc.pt; extra=(--method bc) ;;
  esac
  local out="$O/${level%Level}/$method-s$seed"
  mkdir -p "$out"
  $L last-rl --checkpoint "$ck" "${extra[@]}" --level "BabyAI-$level-v0" --seed "$seed" --steps "$STEPS" \
    --eval-every 20000 --eval-episodes 200 --save-every 2000 --no-progress --out "$out" >> "$out/log" 2>&1
}
export -f job; export L O STEPS
queue() { xargs -P 2 -L 1 bash -c 'job "$@" || echo "failed: $*"' _; }

for seed in 0 1 2; do
  for level in MiniBossLevel SynthSeq; do
    echo "last $level $seed"; echo "bc $level $seed"
  done
done | queue
echo done
