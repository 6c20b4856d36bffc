# closed-loop screen of the foresight prototype on wall-ahead selection scenes (11-21, 5 starts), as session 13's screen.sh
TAG=$1; shift
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/python /work/r14/foresight.py evaluate "$@" --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 \
  --start-set ${SET:-wall-ahead} --scenes 11 --starts 5 --scene-offset 11 --seconds 10 --resolution 168x294 \
  --jobs 2 --batch 5 --no-progress --no-plots --no-constant --out /work/r14/screen-$TAG > /work/r14/screen-$TAG.log 2>&1
echo "rc=$?" >> /work/r14/screen-$TAG.log
