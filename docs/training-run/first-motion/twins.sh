# blind twins of the held-out report: each policy's own mean local motion over its 110 episodes of that start set
# (sim.selection.drift on report.json), flown blind as constant:..., on the same starts
SET=$1; F50=$2; OWN=$3
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate --policy dvgformer-f50-blind=constant:$F50 --policy dvgformer-blind=constant:$OWN \
  --start-set $SET --scenes 11 --starts 10 --seconds 10 --resolution 168x294 --jobs 1 --batch 5 --no-progress --no-plots \
  --no-constant --out /work/r14/twins-$SET > /work/r14/twins-$SET.log 2>&1
echo "rc=$?" >> /work/r14/twins-$SET.log
