# closed-loop screen on the selection scenes (11-21, 5 starts each = 55), as session 14's screen_cli.sh
TAG=$1; SET=$2; shift 2
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate "$@" \
  --start-set $SET --scenes 11 --starts 5 --scene-offset 11 --seconds 10 --resolution 168x294 \
  --jobs ${JOBS:-1} --batch 5 --no-progress --no-plots --no-constant --out /work/r15/screen-$TAG > /work/r15/screen-$TAG.log 2>&1
echo "rc=$?" >> /work/r15/screen-$TAG.log
# as run: C=w2FD step 1000, N=ftNF step 400, S=ftS0b step 400
# bash screen.sh ramp-wall wall-ahead --policy f50=dvgformer-foresight:$C@0.5 --policy f50r=dvgformer-foresight-ramp:$C@0.5
# JOBS=2 bash screen.sh obst obstacle-ahead --policy nf=dvgformer:$N --policy nf-f50r=dvgformer-foresight-ramp:$N@0.5 \
#   --policy fd=dvgformer:$C --policy fd-f50r=dvgformer-foresight-ramp:$C@0.5 --policy yaw-0.0105=constant:-0.0363,-0.2096,0.7912,0,-0.0105,0 --policy orbit
# JOBS=2 bash screen.sh wall wall-ahead --policy nf-f50r=dvgformer-foresight-ramp:$N@0.5 --policy nf=dvgformer:$N \
#   --policy s0b-f50r=dvgformer-foresight-ramp:$S@0.5 --policy s0b=dvgformer:$S
# M=ftNS step 400: JOBS=2 bash screen.sh ns-obst obstacle-ahead --policy ns-f50r=dvgformer-foresight-ramp:$M@0.5
#                  JOBS=2 bash screen.sh ns-wall wall-ahead --policy ns-f50r=dvgformer-foresight-ramp:$M@0.5
