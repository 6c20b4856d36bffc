# Session 16's runs on W2 (3,200 flights), as run; session 15's train.sh with output under r16
NAME=$1; STEPS=$2; MODEL=$3; shift 3
cd /work/main
OMP_NUM_THREADS=${THREADS:-1} .venv/bin/pipeline train --dataset /work/r13/W2/dataset --model $MODEL --preset cpu \
  --set depth=rendered --set data.surprise_weight=10 --set data.first_motion_weight=30 \
  --set feature_cache=/work/r12/W/features --set max_steps=$STEPS --set eval_every=100 --set checkpoint_every=100 \
  --set keep_checkpoints=true --set progress=false "$@" --out /work/r16/runs/$NAME > /work/r16/train-$NAME.log 2>&1
echo "rc=$?" >> /work/r16/train-$NAME.log
# as run (session 16; both at once, OMP 1 each):
# D="--set dvgformer.residual_base=linear --set dvgformer.depth_scale_m=10 --set dvgformer.anticipation_frames=6 --set dvgformer.boa_sees_depth=true"
# bash train.sh ftNL 1000 dvgformer $D --set data.flip_prob=0 --set data.surprise_weight=0 --set lr=1e-4 --set init_from=/work/r15/runs/ftNS/steps/step000400   # 03:50
# bash train.sh ftNH 1000 dvgformer $D --set data.flip_prob=0 --set data.surprise_weight=0 --set lr=2.5e-4 --set init_from=/work/r15/runs/ftNS/steps/step000400   # 03:51
# then: bash select.sh ftNL-1000=/work/r16/runs/ftNL/steps/step001000 ftNH-1000=/work/r16/runs/ftNH/steps/step001000   # 04:54
# then: bash fresh_both.sh   # 05:10
