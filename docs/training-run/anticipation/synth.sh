# 3,200 flights (resumed with --jobs 1 beside a training run): the first 1,600 are session 12's wall set W (same seed and shares, its renders reused through W2/media → W/media)
cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline synth --flights 3200 --obstacle-share 0.5 --wall-share 0.5 --seed 1 --workdir /work/r13/W2 --jobs 1 > /work/r13/synth.log 2>&1
echo "rc=$?" >> /work/r13/synth.log
