# fresh starts (scenes 22-32, 10 starts each = 110), none flown before this session; otherwise session 15 heldout.sh
# (the first learned policy's training mean motion) is added by the report
TAG=$1; SET=$2; shift 2
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate "$@" \
  --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 --policy orbit --policy straight \
  --start-set $SET --scenes 11 --starts 10 --scene-offset 22 --seconds 10 --resolution 168x294 \
  --jobs ${JOBS:-2} --batch 5 --no-progress --no-plots --out /work/r16/fresh-$TAG > /work/r16/fresh-$TAG.log 2>&1
echo "rc=$?" >> /work/r16/fresh-$TAG.log
