cd /work/main
for SET in obstacle-ahead training; do
.venv/bin/pipeline evaluate --policy dvgformer-metric-sw10=dvgformer:/work/r9/runs/dvgformer-metric-sw10/checkpoint \
  --policy dvgformer-rd=dvgformer:/work/r8/runs/dvgformer-rd/checkpoint --policy rt1-rd=rt1:/work/r8/runs/rt1-rd/checkpoint \
  --policy straight --start-set $SET --scenes 11 --starts 10 --seconds 10 --resolution 168x294 \
  --jobs 2 --batch 10 --no-progress --out /work/r9/eval-final-$SET
done
.venv/bin/pipeline reaction /work/r9/eval-final-obstacle-ahead/report.json /work/r9/eval-final-training/report.json --out /work/r9/reaction-final.json
