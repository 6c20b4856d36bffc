# Session 18: one model of the from-scratch pair ($1 = sRD or sND) at step $2 on the confirmation starts
# (scenes 44-54, both start sets), flown as ftC was in confirm.sh; $3 = jobs
S=$(printf %06d $2)
cd /work/main
V=/work/main/.venv/bin
for s in obstacle-ahead:obst wall-ahead:wall; do
  OMP_NUM_THREADS=1 $V/pipeline evaluate --policy $1$2=dvgformer-foresight-ramp:/work/r18/runs/$1/steps/step$S@0.5 \
    --start-set ${s%%:*} --scenes 11 --starts 10 --scene-offset 44 --seconds 10 \
    --resolution 168x294 --jobs ${3:-2} --batch 5 --no-progress --no-plots --out /work/r18/eval-$1-${s##*:} > /work/r18/eval-$1-${s##*:}.log 2>&1
  echo "rc=$?" >> /work/r18/eval-$1-${s##*:}.log
done
