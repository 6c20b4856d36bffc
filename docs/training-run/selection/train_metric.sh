cd /work/main
.venv/bin/pipeline train --dataset /work/r8/W/dataset --model dvgformer --preset cpu \
  --set depth=rendered --set dvgformer.residual_base=linear \
  --set dvgformer.depth_scale_m=10 --set max_steps=1200 --set eval_every=100 \
  --set checkpoint_every=100 --set progress=false --out /work/r10/runs/dvgformer-metric
