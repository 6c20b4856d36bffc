# RT-1 at 1,000 steps in all (rt1c step 400) on the confirmation starts (scenes 44-54), both start sets, paired later with
# ftC's episodes of confirm.sh by pair_reports.py
cd /work/main
for s in obstacle-ahead:obst wall-ahead:wall; do
  OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate --policy rt1-w2-1000=rt1:/work/r17/runs/rt1c/steps/step000400 --no-constant \
    --start-set ${s%%:*} --scenes 11 --starts 10 --scene-offset 44 --seconds 10 --resolution 168x294 --jobs 2 --batch 5 \
    --no-progress --no-plots --out /work/r17/confirm-rt1-${s##*:} > /work/r17/confirm-rt1-${s##*:}.log 2>&1
  echo "rc=$?" >> /work/r17/confirm-rt1-${s##*:}.log
done
