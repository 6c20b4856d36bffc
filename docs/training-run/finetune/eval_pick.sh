# the pick on the reporting scenes (0-10), 110 starts per set, beside its blind mean motion, both RT-1s, straight, constant
# usage: eval_pick.sh NAME CKPT BLIND_MOTION(six numbers)
NAME=$1; CK=$2; BLIND=$3
cd /work/main
for SET in obstacle-ahead training; do
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate --policy $NAME=dvgformer:$CK --policy $NAME-blind=constant:$BLIND \
  --policy rt1-rd=rt1:/work/r8/runs/rt1-rd/checkpoint --policy rt1-metric=rt1:/work/r11/runs/rt1-metric/checkpoint \
  --policy straight --start-set $SET --scenes 11 --starts 10 --seconds 10 --resolution 168x294 \
  --jobs 2 --batch 10 --no-progress --no-plots --out /work/r11/report-$NAME-$SET > /work/r11/report-$NAME-$SET.log 2>&1
done
.venv/bin/pipeline reaction /work/r11/report-$NAME-obstacle-ahead/report.json /work/r11/report-$NAME-training/report.json --out /work/r11/reaction-$NAME.json > /work/r11/reaction-$NAME.log 2>&1
grep -h "collision" /work/r11/report-$NAME-*.log
