#!/usr/bin/env bash
# Issue 37, part 2's last figure: the look-ahead oracle's ceiling on Table 1's five evaluation levels
# (100 episodes per level, last-eval's seeds, each level's own step limit) for the chosen library's five
# training seeds, each beside p and its paired BC seed on the same episodes. One job at a time, one thread
# (BossLevel alone about 1.4 core-hours a library: failures run to the 2,880-step limit); resumable episode by
# episode, and a later run with more EPISODES keeps the episodes done:
#   bash docs/results/skills37/oracle_seeds.sh runs [SEEDS] [EPISODES]
#       (after seeds.sh; SEEDS default "0 1 2 3 4", EPISODES per level default 100: last-eval's first ones)
set -eo pipefail
R="${1:-runs}"
SEEDS="${2:-0 1 2 3 4}"
EPISODES="${3:-100}"
S="$R/seeds37"
export OMP_NUM_THREADS=1
VALDEMOS="$R/skills/val_demos,$R/skills/val_demos2"
for s in $SEEDS; do
  if [[ $s == 0 ]]; then ck="$R/v37/lambda1/checkpoint.pt"; bc=pretrained/bc.pt
  else ck="$S/last$s/checkpoint.pt"; bc="$S/bc$s/checkpoint.pt"; fi
  out="$S/last$s.oracle"
  grep -qs "\"episodes\": \"$EPISODES\"" "$out/oracle/oracle.json" && continue
  resume=(); [[ -d "$out" ]] && resume=(--resume)
  ./last run last-skills "$ck" --demos "$VALDEMOS" --oracle --baseline "$bc" --workers 1 --no-gallery \
    --episodes "$EPISODES" --no-progress "${resume[@]}" --out "$out" > "$out.log" 2>&1
  echo "seed $s done ($EPISODES episodes a level): $out/oracle/table.md"
done
