cd /work/main
for SET in obstacle-ahead training; do
.venv/bin/pipeline evaluate --policy metric-sw10-step600=dvgformer:/work/r9/keep/step600 --no-constant \
  --start-set $SET --scenes 11 --starts 10 --seconds 10 --resolution 168x294 \
  --jobs 2 --batch 10 --no-progress --no-plots --out /work/r9/eval600-$SET > /work/r9/eval600-$SET.log 2>&1
done
.venv/bin/pipeline reaction /work/r9/eval600-obstacle-ahead/report.json /work/r9/eval600-training/report.json
grep collision /work/r9/eval600-*.log
