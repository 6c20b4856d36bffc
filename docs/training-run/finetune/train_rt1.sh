# RT-1 with the metric depth stand-in (depth_scale_m=10), as rt1-rd otherwise (cpu preset, 300 steps)
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline train --dataset /work/r8/W/dataset --model rt1 --preset cpu \
  --set depth=rendered --set rt1.depth_scale_m=10 --set max_steps=300 --set eval_every=100 \
  --set checkpoint_every=100 --set keep_checkpoints=true --set progress=false --out /work/r11/runs/rt1-metric
