cd /work/main
/usr/bin/time -v .venv/bin/pipeline train --dataset /work/r8/W/dataset --model rt1 --preset cpu \
  --set depth=rendered --set max_steps=300 --set eval_every=300 --force \
  --set checkpoint_every=100 --set progress=false --out /work/r8/runs/rt1-rd
