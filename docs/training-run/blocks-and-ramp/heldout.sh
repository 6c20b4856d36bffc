# the held-out report (scenes 0-10, 10 starts each = 110), every policy on the same starts; `constant`
# (the first learned policy's training mean motion) is added by the report
TAG=$1; SET=$2; shift 2
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate "$@" \
  --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 --policy orbit --policy straight \
  --start-set $SET --scenes 11 --starts 10 --seconds 10 --resolution 168x294 \
  --jobs ${JOBS:-2} --batch 5 --no-progress --no-plots --out /work/r15/heldout-$TAG > /work/r15/heldout-$TAG.log 2>&1
echo "rc=$?" >> /work/r15/heldout-$TAG.log
# bash /work/r15/heldout.sh wall wall-ahead --policy nf-f50r=dvgformer-foresight-ramp:/work/r15/runs/ftNF/steps/step000400@0.5 --policy nf=dvgformer:/work/r15/runs/ftNF/steps/step000400 --policy rt1-w2=rt1:/work/r15/runs/rt1W2/steps/step000600
# bash /work/r15/heldout.sh obst obstacle-ahead --policy nf-f50r=dvgformer-foresight-ramp:/work/r15/runs/ftNF/steps/step000400@0.5 --policy nf=dvgformer:/work/r15/runs/ftNF/steps/step000400 --policy rt1-w2=rt1:/work/r15/runs/rt1W2/steps/step000600
# JOBS=2 bash heldout.sh ns-obst obstacle-ahead --policy ns-f50r=dvgformer-foresight-ramp:/work/r15/runs/ftNS/steps/step000400@0.5  (after the others: a second candidate)
# JOBS=2 bash heldout.sh ns-wall wall-ahead --policy ns-f50r=dvgformer-foresight-ramp:/work/r15/runs/ftNS/steps/step000400@0.5
