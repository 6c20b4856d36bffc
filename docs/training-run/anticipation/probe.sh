# the departure-onset probe (reference-l1's model.departures) on session 12's wall-set checkpoints, validation windows of W
cd /work/main
for c in wS-sw10/steps/step000400 wS-sw10/steps/step000800 wA-sw3/steps/step000500; do
  name=$(echo $c | sed 's|/steps/step000|-|')
  OMP_NUM_THREADS=1 .venv/bin/pipeline reference-l1 --dataset /work/r12/W/dataset --checkpoint /work/r12/runs/$c --out /work/r13/probe/$name.json > /work/r13/probe/$name.log 2>&1
  echo "rc=$?" >> /work/r13/probe/$name.log
done
