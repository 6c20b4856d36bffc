# session 12's from-scratch recipe on the wall set W (wS-sw10: metric depth, linear base, surprise weight 10,
# lr 5e-4), plus the anticipation head: the <BoA> output also predicts the mean motion of the next H frames
NAME=$1; STEPS=$2; DATA=$3; shift 3
cd /work/main
OMP_NUM_THREADS=${THREADS:-1} .venv/bin/pipeline train --dataset $DATA --model dvgformer --preset cpu \
  --set depth=rendered --set dvgformer.residual_base=linear --set dvgformer.depth_scale_m=10 \
  --set data.surprise_weight=10 --set feature_cache=/work/r12/W/features \
  --set max_steps=$STEPS --set eval_every=100 --set checkpoint_every=100 --set keep_checkpoints=true --set progress=false \
  "$@" --out /work/r13/runs/$NAME > /work/r13/train-$NAME.log 2>&1
echo "rc=$?" >> /work/r13/train-$NAME.log
