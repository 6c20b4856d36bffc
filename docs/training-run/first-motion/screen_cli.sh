# wall-ahead selection screen (scenes 11-21, 5 starts) of kept steps, each flown as it is and with foresight
# (dvgformer-foresight: the anticipation head's guess flown), beside the blind 9°/s turn
RUN=$1; TAG=$2
cd /work/main
P=""
for S in ${STEPS:-600}; do
  C=/work/r14/runs/$RUN/steps/step$(printf %06d $S)
  P="$P --policy $RUN-$S=dvgformer:$C --policy $RUN-$S-f100=dvgformer-foresight:$C"
  [ -n "$HALF" ] && P="$P --policy $RUN-$S-f50=dvgformer-foresight:$C@0.5"
done
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate $P --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 \
  --start-set ${SET:-wall-ahead} --scenes ${SCENES:-11} --starts ${STARTS:-5} --scene-offset ${OFFSET:-11} --seconds 10 --resolution 168x294 \
  --jobs ${JOBS:-2} --batch 5 --no-progress --no-plots --no-constant ${EXTRA} --out /work/r14/screen-$RUN$TAG > /work/r14/screen-$RUN$TAG.log 2>&1
echo "rc=$?" >> /work/r14/screen-$RUN$TAG.log
