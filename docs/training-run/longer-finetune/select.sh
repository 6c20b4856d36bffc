# the screen, as the committed command: select-checkpoint flying each candidate as ramped foresight 0.5,
# obstacle-ahead + clear + wall-ahead starts on selection scenes 11-21 x 5, with the L1 gate (measurably below linear)
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline select-checkpoint "$@" --fly-as dvgformer-foresight-ramp@0.5 \
  --dataset /work/r13/W2/dataset --walls --scenes 11 --starts 5 --seconds 10 --resolution 168x294 \
  --jobs ${JOBS:-2} --batch 5 --no-progress --out /work/r16/select > /work/r16/select.log 2>&1
echo "rc=$?" >> /work/r16/select.log
