# the incumbents on the never-flown scenes 33-43, both start sets (as run, 06:57)
P="--policy nh1000-f50r=dvgformer-foresight-ramp:/work/main/docs/training-run/longer-finetune/checkpoints/dvgformer-w2NH-step1000@0.5 --policy rt1-w2=rt1:/work/main/docs/training-run/blocks-and-ramp/checkpoints/rt1-w2-step600"
bash /work/r17/fresh.sh inc-obst obstacle-ahead $P
bash /work/r17/fresh.sh inc-wall wall-ahead $P
