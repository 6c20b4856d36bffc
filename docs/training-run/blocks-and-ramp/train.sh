# Session 15's runs on W2 (3,200 flights), as run; the recipe is session 14's train.sh (first-motion/train.sh)
NAME=$1; STEPS=$2; MODEL=$3; shift 3
cd /work/main
OMP_NUM_THREADS=${THREADS:-1} .venv/bin/pipeline train --dataset /work/r13/W2/dataset --model $MODEL --preset cpu \
  --set depth=rendered --set data.surprise_weight=10 --set data.first_motion_weight=30 \
  --set feature_cache=/work/r12/W/features --set max_steps=$STEPS --set eval_every=100 --set checkpoint_every=100 \
  --set keep_checkpoints=true --set progress=false "$@" --out /work/r15/runs/$NAME > /work/r15/train-$NAME.log 2>&1
echo "rc=$?" >> /work/r15/train-$NAME.log
# as run (session 15; two or three at a time, OMP 1 each):
# bash train.sh rt1W2 1000 rt1 --set rt1.depth_scale_m=10                              # stopped at step 600 (≈ 5 s a step)
# D="--set dvgformer.residual_base=linear --set dvgformer.depth_scale_m=10 --set dvgformer.anticipation_frames=6 --set dvgformer.boa_sees_depth=true"
# bash train.sh ftS0 400 dvgformer $D --set data.surprise_weight=0 --set lr=1e-4 --set init_from=/work/r14/runs/w2FD/steps/step001000
# bash train.sh ftS0b 400 dvgformer $D --set data.surprise_weight=0 --set lr=1e-4 --set init_from=/work/r15/runs/ftS0/steps/step000400
# bash train.sh ftNF 400 dvgformer $D --set data.flip_prob=0 --set lr=2.5e-4 --set init_from=/work/r14/runs/w2FD/steps/step001000
# pipeline reference-l1 --dataset /work/r13/W2/dataset --checkpoint /work/r15/runs/rt1W2/steps/step000600
# THREADS=2 bash train.sh ftNS 400 dvgformer $D --set data.flip_prob=0 --set data.surprise_weight=0 --set lr=1e-4 --set init_from=/work/r15/runs/ftNF/steps/step000400
