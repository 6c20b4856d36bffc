# every kept step of both wall fine-tunes on wall-ahead selection scenes (11-21, 5 starts), beside orbit and the blind turn
cd /work/main
P=""
for R in wA-sw3 wB-sw10-lr2; do for S in 100 200 300 400 500; do
  P="$P --policy $R-$S=dvgformer:/work/r12/runs/$R/steps/step$(printf %06d $S)"
done; done
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate $P --policy orbit --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 \
  --start-set wall-ahead --scenes 11 --starts 5 --scene-offset 11 --seconds 10 --resolution 168x294 \
  --jobs 2 --batch 5 --no-progress --no-plots --no-constant --out /work/r12/screen-walls > /work/r12/screen-walls.log 2>&1
