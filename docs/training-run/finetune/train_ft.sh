# fine-tune the metric-depth run (step 1200, L1 below linear) with one lever; usage: train_ft.sh NAME STEPS --set ...
NAME=$1; STEPS=$2; shift 2
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline train --dataset /work/r8/W/dataset --model dvgformer --preset cpu \
  --set depth=rendered --set dvgformer.residual_base=linear --set dvgformer.depth_scale_m=10 \
  --set init_from=/work/r10/runs/dvgformer-metric/checkpoint "$@" --set max_steps=$STEPS --set eval_every=100 \
  --set checkpoint_every=100 --set keep_checkpoints=true --set progress=false --out /work/r11/runs/$NAME
