cd /work/main
/usr/bin/time -v .venv/bin/pipeline train --dataset W/dataset --model dvgformer --preset cpu \
  --set depth=rendered --set dvgformer.residual_base=linear --set data.surprise_weight=10 \
  --set dvgformer.depth_scale_m=10 --set max_steps=900 --set eval_every=100 \
  --set checkpoint_every=100 --set progress=false --out runs/dvgformer-metric-sw10
