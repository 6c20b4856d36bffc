# a run's kept steps on wall-ahead selection scenes (11-21, 5 starts each), beside orbit and the blind 9°/s turn,
# exactly as session 12 screened wS-sw10 (docs/training-run/walls/screen_scratch.sh)
RUN=$1; TAG=$2
cd /work/main
P=""
for S in ${STEPS:-300 400 500 600 700 800}; do P="$P --policy $RUN-$S=dvgformer:/work/r13/runs/$RUN/steps/step$(printf %06d $S)"; done
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate $P --policy orbit --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 \
  --start-set ${SET:-wall-ahead} --scenes 11 --starts 5 --scene-offset 11 --seconds 10 --resolution 168x294 \
  --jobs 2 --batch 5 --no-progress --no-plots --no-constant --out /work/r13/screen-$RUN$TAG > /work/r13/screen-$RUN$TAG.log 2>&1
echo "rc=$?" >> /work/r13/screen-$RUN$TAG.log
