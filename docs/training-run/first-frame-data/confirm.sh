# The confirmation of ftC-600 on never-flown scenes 44-54 (PLAN.md addendum), both start sets, then its blind twins
cd /work/main
V=/work/main/.venv/bin
D=/work/main/docs/training-run
P="--policy ftC600-f50r=dvgformer-foresight-ramp:/work/r17/runs/ftC/steps/step000600@0.5 --policy rt1-w2=rt1:$D/blocks-and-ramp/checkpoints/rt1-w2-step600 --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 --policy orbit --policy straight"
for s in obstacle-ahead:obst wall-ahead:wall; do
  OMP_NUM_THREADS=1 $V/pipeline evaluate $P --start-set ${s%%:*} --scenes 11 --starts 10 --scene-offset 44 --seconds 10 \
    --resolution 168x294 --jobs 2 --batch 5 --no-progress --no-plots --out /work/r17/confirm-${s##*:} > /work/r17/confirm-${s##*:}.log 2>&1
  echo "rc=$?" >> /work/r17/confirm-${s##*:}.log
done
for s in obstacle-ahead:obst wall-ahead:wall; do
  $V/python /work/r17/twins.py fly /work/r17/confirm-${s##*:} /work/r17/confirm-twins-${s##*:} ${s%%:*} 44 ftC600-f50r
  $V/python /work/r17/twins.py pair /work/r17/confirm-${s##*:} /work/r17/confirm-twins-${s##*:} ${s%%:*} 44 ftC600-f50r
done
