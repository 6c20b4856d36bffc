# wait for each run's step 1000, then fly it; then the paired tables and the reference L1s
cd /work/r18
until grep -q "rc=" train-sRD.log; do sleep 20; done
bash eval_one.sh sRD 1000 1
until grep -q "rc=" train-sND.log; do sleep 20; done
bash eval_one.sh sND 1000 2
for s in obst wall; do
  /work/main/.venv/bin/python /work/r17/pair_reports.py eval-sRD-$s,eval-sND-$s,/work/r17/confirm-$s sRD1000 sND1000 > pair-$s.md
done
for n in sRD sND; do
  OMP_NUM_THREADS=1 /work/main/.venv/bin/pipeline reference-l1 --dataset /work/r17/W2/dataset \
    --checkpoint /work/r18/runs/$n/steps/step001000 --out /work/r18/reference_l1-$n-step1000.json > ref-$n.log 2>&1 &
done
wait
echo all-done > wait_eval.done
