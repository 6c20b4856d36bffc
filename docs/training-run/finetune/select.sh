# closed-loop selection with the L1 gate over the fine-tunes' kept steps (+ their starting point)
# usage: select.sh 1|2  (1: metric step 1200, sw3 300-600, sw3-lr1 100-400; 2: sw10-lr1 100-400); same scenes and starts
cd /work/main
if [ "$1" = 1 ]; then
  C="metric1200=/work/r10/keep-metric/step1200"
  for s in 300 400 500 600; do C="$C sw3-$s=/work/r11/runs/ft-sw3/steps/step000$s"; done
  for s in 100 200 300 400; do C="$C sw3-lr1-$s=/work/r11/runs/ft-sw3-lr1/steps/step000$s"; done
else
  C=""; for s in 100 200 300 400; do C="$C sw10-lr1-$s=/work/r11/runs/ft-sw10-lr1/steps/step000$s"; done
fi
OMP_NUM_THREADS=1 .venv/bin/pipeline select-checkpoint $C --dataset /work/r8/W/dataset --out /work/r11/select-ft$1 \
  --scenes 11 --starts 5 --jobs 2 --batch 11 --no-progress
