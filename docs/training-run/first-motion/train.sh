# Session 14's two runs on W2 (3,200 flights), as run. The recipe is session 13's
# (anticipation/train_anticipation.sh: metric depth, linear base, surprise weight 10, lr 5e-4,
# anticipation head H = 6); what each adds follows "$@".
#   w2F30: fine-tuned 400 steps from w2Ant-h6 step 1000 with data.first_motion_weight=30
#   w2FD:  from scratch, 1,000 steps, first_motion_weight=30 and dvgformer.boa_sees_depth=true
NAME=$1; STEPS=$2; DATA=$3; shift 3
cd /work/main
OMP_NUM_THREADS=${THREADS:-1} .venv/bin/pipeline train --dataset $DATA --model dvgformer --preset cpu \
  --set depth=rendered --set dvgformer.residual_base=linear --set dvgformer.depth_scale_m=10 --set data.surprise_weight=10 \
  --set feature_cache=/work/r12/W/features --set max_steps=$STEPS --set eval_every=100 --set checkpoint_every=100 \
  --set keep_checkpoints=true --set progress=false "$@" --out /work/r14/runs/$NAME > /work/r14/train-$NAME.log 2>&1
echo "rc=$?" >> /work/r14/train-$NAME.log
# THREADS=2 bash train.sh w2F30 400 /work/r13/W2/dataset --set dvgformer.anticipation_frames=6 \
#   --set data.first_motion_weight=30 --set init_from=/work/r13/runs/w2Ant-h6/steps/step001000
# THREADS=1 bash train.sh w2FD 1000 /work/r13/W2/dataset --set dvgformer.anticipation_frames=6 \
#   --set data.first_motion_weight=30 --set dvgformer.boa_sees_depth=true
