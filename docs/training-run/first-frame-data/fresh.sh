# Session 17's closed loop: never-flown scenes 33-43, 10 starts each (110); session 16's fresh.sh with the offset and folders moved
TAG=$1; SET=$2; shift 2
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate "$@" \
  --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 --policy orbit --policy straight \
  --start-set $SET --scenes 11 --starts 10 --scene-offset 33 --seconds 10 --resolution 168x294 \
  --jobs ${JOBS:-2} --batch 5 --no-progress --no-plots --out /work/r17/fresh-$TAG > /work/r17/fresh-$TAG.log 2>&1
echo "rc=$?" >> /work/r17/fresh-$TAG.log
