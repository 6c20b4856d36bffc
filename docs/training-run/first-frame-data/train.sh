# Session 17's fine-tunes, as run: session 16's train.sh with the dataset as an argument and output under r17
NAME=$1; STEPS=$2; DATASET=$3; shift 3
cd /work/main
OMP_NUM_THREADS=${THREADS:-1} .venv/bin/pipeline train --dataset $DATASET --model dvgformer --preset cpu \
  --set depth=rendered --set data.surprise_weight=0 --set data.first_motion_weight=30 --set data.flip_prob=0 \
  --set dvgformer.residual_base=linear --set dvgformer.depth_scale_m=10 --set dvgformer.anticipation_frames=6 \
  --set dvgformer.boa_sees_depth=true --set lr=2.5e-4 --set init_normalizer=true \
  --set init_from=/work/main/docs/training-run/longer-finetune/checkpoints/dvgformer-w2NH-step1000 \
  --set feature_cache=/work/r17/features --set max_steps=$STEPS --set eval_every=100 --set checkpoint_every=100 \
  --set keep_checkpoints=true --set progress=false "$@" --out /work/r17/runs/$NAME > /work/r17/train-$NAME.log 2>&1
echo "rc=$?" >> /work/r17/train-$NAME.log
