# the held-out report (scenes 0-10, 10 starts each = 110) of the selected checkpoint, flown with foresight 0.5 and as
# it is, beside RT-1 (session 10's rt1-metric, trained on another 1,600-flight set), the blind 9°/s turn, orbit,
# straight and constant (the checkpoint's training mean motion, added by the report)
C=$1; SET=$2
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate --policy dvgformer-f50=dvgformer-foresight:$C@0.5 --policy dvgformer=dvgformer:$C \
  --policy rt1=rt1:docs/training-run/finetune/checkpoints/rt1-metric \
  --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 --policy orbit --policy straight \
  --start-set $SET --scenes 11 --starts 10 --seconds 10 --resolution 168x294 \
  --jobs ${JOBS:-2} --batch 5 --no-progress --no-plots --out /work/r14/heldout-$SET > /work/r14/heldout-$SET.log 2>&1
echo "rc=$?" >> /work/r14/heldout-$SET.log
