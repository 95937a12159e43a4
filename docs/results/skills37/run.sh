#!/usr/bin/env bash
# Issue 37, part 2: the library variants, trained and measured on validation levels only.
# Resumable: each stage is skipped when its output exists. Run from the checkout root:
#   bash docs/results/skills37/run.sh runs            (data in runs/data/demos, held-out demos in runs/skills/val_demos*)
# The choice rule, fixed before any variant ran (docs/RESULTS.md, issue 37): among the variants whose
# validation success is within 3 points of the best, the highest oracle ceiling on validation; ties go
# to the higher steerability NMI.
set -eo pipefail
R="${1:-runs}"
L="./last run"
VAL=BabyAI-GoTo-v0,BabyAI-Pickup-v0,BabyAI-PutNextS6N3-v0,BabyAI-GoToImpUnlock-v0,BabyAI-KeyCorridorS4R3-v0,BabyAI-OpenDoorsOrderN4-v0,BabyAI-MoveTwoAcrossS5N2-v0,BabyAI-GoToSeq-v0
EPOCHS="${EPOCHS:-20}"
export OMP_NUM_THREADS=1
# name | last-train arguments (every variant: LAST as chosen, App. E's MDL, seed 0, on the default set)
VARIANTS=(
  "last|--lambda 0.1 --beta-logit-scale 0.1"
  "g-in-p|--lambda 0.1 --beta-logit-scale 0.1 --pi-goal false"
  "subtasks|--lambda 0.1 --beta-logit-scale 0.1 --segmentation subtasks"
  "g-in-p-subtasks|--lambda 0.1 --beta-logit-scale 0.1 --pi-goal false --segmentation subtasks"
  "pi-skill|--lambda 0.1 --beta-logit-scale 0.1 --pi-history skill"
  "expert|--lambda 0.1 --beta-logit-scale 0.1 --segmentation expert"
  "lambda1|--lambda 1 --beta-logit-scale 0.1"
)
[[ -f "$R/data/demos/w0/segmentation/subtasks.jsonl" ]] || $L last-segment "$R/data/demos" --rules subtasks --no-progress
for d in "$R"/skills/val_demos*; do
  [[ -f "$d/w0/segmentation/subtasks.jsonl" ]] || $L last-segment "$d" --rules subtasks --no-progress
done
train() {  # name args...
  local name="$1"; shift
  # a finished run at these epochs returns at once; an interrupted one resumes
  $L last-train "$R/data/demos" --out "$R/v37/$name" --seed 0 --epochs "$EPOCHS" --no-progress "$@" > "$R/v37/$name.train.log" 2>&1
}
measure() {  # name [min-skill-steps]
  local name="$1" m="${2:-0}" tag="$1${2:+-min$2}"
  [[ -f "$R/v37/$tag.val/table.md" ]] || $L last-eval "$R/v37/$name" --in-process --levels "$VAL" --episodes 30 \
      --max-steps 384 --min-skill-steps "$m" --out "$R/v37/$tag.val" --no-progress > "$R/v37/$tag.val.log" 2>&1
  [[ -n "$2" || -f "$R/v37/$name.skills/steer.json" ]] || $L last-skills "$R/v37/$name" \
      --demos "$R/skills/val_demos,$R/skills/val_demos2" --oracle --levels "$VAL" --episodes 15 --max-steps 384 --workers 1 \
      --out "$R/v37/$name.skills" > "$R/v37/$name.skills.log" 2>&1
}
mkdir -p "$R/v37"
# two trainings at a time, one thread each; each variant measured as soon as it is trained
run_one() { local name="${1%%|*}" args="${1#*|}"; train "$name" $args && measure "$name"; }
pids=()
for v in "${VARIANTS[@]}"; do
  run_one "$v" & pids+=($!)
  if (( ${#pids[@]} >= 2 )); then wait "${pids[0]}" || echo "a variant failed: see $R/v37/*.log"; pids=("${pids[@]:1}"); fi
done
for p in "${pids[@]}"; do wait "$p" || echo "a variant failed: see $R/v37/*.log"; done
measure last 4   # skills that last: p re-decides no sooner than 4 steps (test time)
measure g-in-p-subtasks 4
echo done
