# the from-scratch run's step 400 (the one step that passed more walls than orbit and the blind turn) through every gate but L1
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline select-checkpoint wS-400=/work/r12/runs/wS-sw10/steps/step000400 --walls --blind-twins \
  --batch 5 --no-progress --out /work/r12/select-wS400 > /work/r12/select-wS400.log 2>&1
