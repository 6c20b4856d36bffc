# from scratch on the wall set: metric depth, linear base, surprise weight 10 (session 10's reacting recipe)
NAME=$1; STEPS=$2; shift 2
cd /work/main
OMP_NUM_THREADS=${THREADS:-1} .venv/bin/pipeline train --dataset /work/r12/W/dataset --model dvgformer --preset cpu \
  --set depth=rendered --set dvgformer.residual_base=linear --set dvgformer.depth_scale_m=10 \
  --set max_steps=$STEPS --set eval_every=100 --set checkpoint_every=100 --set keep_checkpoints=true --set progress=false \
  "$@" --out /work/r12/runs/$NAME > /work/r12/train-$NAME.log 2>&1
echo "rc=$?" >> /work/r12/train-$NAME.log
