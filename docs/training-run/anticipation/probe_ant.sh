# reference-l1 (departures, anticipation) for wAnt-h6's steps 300 and 800, then the wall screen of steps 600-800
cd /work/main
for S in 800 300; do
  OMP_NUM_THREADS=1 .venv/bin/pipeline reference-l1 --dataset /work/r12/W/dataset --checkpoint /work/r13/runs/wAnt-h6/steps/step000$S --out /work/r13/probe/wAnt-h6-$S.json > /work/r13/probe/wAnt-h6-$S.log 2>&1
done
STEPS="600 700 800" bash /work/r13/screen.sh wAnt-h6 -b
