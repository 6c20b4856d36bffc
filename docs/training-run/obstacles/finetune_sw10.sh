cd /work/main
/usr/bin/time -v .venv/bin/pipeline train --dataset W/dataset --model dvgformer --preset cpu \
  --set depth=rendered --set dvgformer.residual_base=linear --set data.surprise_weight=10 \
  --set init_from=runs/dvgformer-rd/checkpoint --set lr=2e-4 --set max_steps=400 --set eval_every=100 \
  --set checkpoint_every=100 --set progress=false --out runs/dvgformer-rd-sw10
