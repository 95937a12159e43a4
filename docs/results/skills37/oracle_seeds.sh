#!/usr/bin/env bash
# Issue 37, part 2's last figure: the look-ahead oracle's ceiling on Table 1's five evaluation levels
# (100 episodes per level, last-eval's seeds, each level's own step limit) for the chosen library's five
# training seeds, each beside p and its paired BC seed on the same episodes. One job at a time, one thread
# (about 2 core-hours a library); resumable episode by episode:
#   bash docs/results/skills37/oracle_seeds.sh runs [SEEDS]      (after seeds.sh; SEEDS default "0 1 2 3 4")
set -eo pipefail
R="${1:-runs}"
SEEDS="${2:-0 1 2 3 4}"
S="$R/seeds37"
export OMP_NUM_THREADS=1
VALDEMOS="$R/skills/val_demos,$R/skills/val_demos2"
for s in $SEEDS; do
  if [[ $s == 0 ]]; then ck="$R/v37/lambda1/checkpoint.pt"; bc=pretrained/bc.pt
  else ck="$S/last$s/checkpoint.pt"; bc="$S/bc$s/checkpoint.pt"; fi
  out="$S/last$s.oracle"
  [[ -f "$out/oracle/table.md" ]] && continue
  resume=(); [[ -d "$out" ]] && resume=(--resume)
  ./last run last-skills "$ck" --demos "$VALDEMOS" --oracle --baseline "$bc" --workers 1 --no-gallery \
    --no-progress "${resume[@]}" --out "$out" > "$out.log" 2>&1
  echo "seed $s done: $out/oracle/table.md"
done
