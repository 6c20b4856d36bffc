# the chosen checkpoint of a selection, flown on the reporting scenes (0-10) beside RT-1, straight, constant
# usage: eval_chosen.sh NAME CKPT [more --policy args]
NAME=$1; CK=$2; shift 2
cd /work/main
for SET in obstacle-ahead training; do
.venv/bin/pipeline evaluate --policy $NAME=dvgformer:$CK "$@" --policy rt1-rd=rt1:/work/r8/runs/rt1-rd/checkpoint \
  --policy straight --start-set $SET --scenes 11 --starts 10 --seconds 10 --resolution 168x294 \
  --jobs 2 --batch 10 --no-progress --no-plots --out /work/r10/report-$NAME-$SET > /work/r10/report-$NAME-$SET.log 2>&1
done
.venv/bin/pipeline reaction /work/r10/report-$NAME-obstacle-ahead/report.json /work/r10/report-$NAME-training/report.json --out /work/r10/reaction-$NAME.json > /work/r10/reaction-$NAME.log 2>&1
grep -h "collision" /work/r10/report-$NAME-*.log
