# the fresh report, both start sets one after the other (as run)
P="--policy nh1000-f50r=dvgformer-foresight-ramp:/work/r16/runs/ftNH/steps/step001000@0.5 --policy ns400-f50r=dvgformer-foresight-ramp:/work/r15/runs/ftNS/steps/step000400@0.5 --policy rt1-w2=rt1:/work/r15/runs/rt1W2/steps/step000600"
bash /work/r16/fresh.sh obst obstacle-ahead $P
bash /work/r16/fresh.sh wall wall-ahead $P
