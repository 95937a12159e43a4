#!/usr/bin/env bash
# Issue 37, part 2's second half: the library the choice rule chose (run.sh's `lambda1`: LAST as chosen with
# lambda 1, App. E's MDL, q's beta logits x0.1, 20 epochs) with five training seeds against BC's five, on
# Table 1's five evaluation levels. Seed 0 of it is run.sh's runs/v37/lambda1; seed 0 of BC is
# pretrained/bc.pt (pretrained/README.md: the same command, the same default set).
# Resumable: each stage is skipped when its output exists. Two jobs side by side, one thread each:
#   bash docs/results/skills37/seeds.sh runs            (data in runs/data/demos, held-out demos in runs/skills/val_demos*)
# Stages: 1 the trainings, 2 p's zero-shot success (last-eval, 100 episodes per level, each level's own
# limit), 3 each library's steerability on the validation demonstrations.
set -eo pipefail
R="${1:-runs}"
L="./last run"
S="$R/seeds37"
export OMP_NUM_THREADS=1
mkdir -p "$S"
VALDEMOS="$R/skills/val_demos,$R/skills/val_demos2"

job() {  # one line of the queue: kind seed
  local kind="$1" seed="$2"
  case "$kind" in
    last) $L last-train "$R/data/demos" --seed "$seed" --method last --epochs 20 --lambda 1 \
            --beta-logit-scale 0.1 --no-progress --out "$S/last$seed" > "$S/last$seed.train.log" 2>&1 ;;
    bc) $L last-train "$R/data/demos" --seed "$seed" --method bc --epochs 60 --no-progress \
            --out "$S/bc$seed" > "$S/bc$seed.train.log" 2>&1 ;;
    eval) local ck="$3" name="$4"
      [[ -f "$S/$name.eval/table.md" ]] || $L last-eval "$ck" --in-process --episodes 100 --no-progress \
            --out "$S/$name.eval" > "$S/$name.eval.log" 2>&1 ;;
    steer) local ck="$3" name="$4"
      [[ -f "$S/$name.skills/steer.json" ]] || $L last-skills "$ck" --demos "$VALDEMOS" --no-oracle \
            --no-gallery --no-progress --out "$S/$name.skills" > "$S/$name.skills.log" 2>&1 ;;
  esac
}
export -f job; export R L S VALDEMOS
queue() { xargs -P 2 -L 1 bash -c 'job "$@" || echo "failed: $*"' _; }

# 1: trainings, the longest first (a finished training returns at once); seed 0 of each is trained already
printf '%s\n' "bc 1" "last 1" "last 2" "bc 2" "last 3" "last 4" "bc 3" "bc 4" | queue
# 2 and 3: every checkpoint, each its own folder of results
{
  echo "eval 0 $R/v37/lambda1/checkpoint.pt last0"
  for s in 1 2 3 4; do echo "eval $s $S/last$s/checkpoint.pt last$s"; done
  echo "eval 0 pretrained/bc.pt bc0"
  for s in 1 2 3 4; do echo "eval $s $S/bc$s/checkpoint.pt bc$s"; done
  echo "steer 0 $R/v37/lambda1/checkpoint.pt last0"
  for s in 1 2 3 4; do echo "steer $s $S/last$s/checkpoint.pt last$s"; done
} | queue
echo done
