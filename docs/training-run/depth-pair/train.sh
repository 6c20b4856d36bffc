# Session 18's from-scratch pair on W2, as run: NAME STEPS, then what differs ("$@")
NAME=$1; STEPS=$2; shift 2
cd /work/main
OMP_NUM_THREADS=${THREADS:-1} .venv/bin/pipeline train --dataset /work/r17/W2/dataset --model dvgformer --preset cpu \
  --set data.surprise_weight=0 --set data.first_motion_weight=30 --set data.flip_prob=0 \
  --set dvgformer.residual_base=linear --set dvgformer.anticipation_frames=6 --set dvgformer.boa_sees_depth=true \
  --set lr=5e-4 --set feature_cache=/work/r17/features --set max_steps=$STEPS --set eval_every=100 \
  --set checkpoint_every=100 --set keep_checkpoints=true --set progress=false "$@" \
  --out /work/r18/runs/$NAME > /work/r18/train-$NAME.log 2>&1
echo "rc=$?" >> /work/r18/train-$NAME.log
# bash train.sh sRD 1000 --set depth=rendered --set dvgformer.depth_scale_m=10
# bash train.sh sND 1000
