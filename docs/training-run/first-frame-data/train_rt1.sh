# RT-1 on W2 to 1,000 steps in all: session 15's rt1W2 (stopped at step 600 of a 1,000-step cosine at lr 5e-4) continued
# for 400 steps from its committed step 600, at the lr its schedule had reached there (1.8e-4), with a fresh cosine to 0
cd /work/main
OMP_NUM_THREADS=${THREADS:-2} .venv/bin/pipeline train --dataset /work/r17/W2/dataset --model rt1 --preset cpu \
  --set depth=rendered --set data.surprise_weight=10 --set data.first_motion_weight=30 --set rt1.depth_scale_m=10 \
  --set lr=1.8e-4 --set init_normalizer=true \
  --set init_from=/work/main/docs/training-run/blocks-and-ramp/checkpoints/rt1-w2-step600 \
  --set feature_cache=/work/r17/features --set max_steps=400 --set eval_every=100 --set checkpoint_every=100 \
  --set keep_checkpoints=true --set progress=false --out /work/r17/runs/rt1c > /work/r17/train-rt1c.log 2>&1
echo "rc=$?" >> /work/r17/train-rt1c.log
