cd /work/main
OMP_NUM_THREADS=1 .venv/bin/pipeline synth --flights 1600 --obstacle-share 0.5 --wall-share 0.5 --seed 1 --workdir /work/r12/W --jobs 2 > /work/r12/synth.log 2>&1
echo "rc=$?" >> /work/r12/synth.log
