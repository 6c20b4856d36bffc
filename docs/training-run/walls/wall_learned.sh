# committed checkpoints on wall-ahead, reporting scenes 0-10, 110 starts (constant row: the first checkpoint's mean motion)
cd /work/main
C=docs/training-run
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate \
  --policy sw10-step500=dvgformer:$C/selection/checkpoints/dvgformer-metric-sw10-step500 \
  --policy ft-sw3-lr1-200=dvgformer:$C/finetune/checkpoints/dvgformer-ft-sw3-lr1-step200 \
  --policy metric=dvgformer:$C/selection/checkpoints/dvgformer-metric \
  --policy rt1-metric=rt1:$C/finetune/checkpoints/rt1-metric --policy rt1-rd=rt1:$C/obstacles/checkpoints/rt1-rd \
  --policy straight --start-set ${SET:-wall-ahead} --scenes 11 --starts 10 --seconds 10 --resolution 168x294 \
  --jobs 2 --batch 10 --no-progress --no-plots --out /work/r12/learned-${SET:-wall-ahead} > /work/r12/learned-${SET:-wall-ahead}.log 2>&1
