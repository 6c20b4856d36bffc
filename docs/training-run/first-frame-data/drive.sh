# Session 17's data and training, as run (after synthW2 and synthB2, queued at 06:48)
cd /work/r17
P=/work/main/.venv/bin/pipeline
until grep -q rc= synthB2.log 2>/dev/null; do sleep 10; done
$P synth --flights 1000 --obstacle-share 1 --wall-share 0.3 --seed 8 --types flyover,orbit,reveal,pan,follow_terrain,street \
  --workdir /work/r17/B3 --jobs 2 --no-progress > synthB3.log 2>&1; echo rc=$? >> synthB3.log
/work/main/.venv/bin/python merge_exports.py /work/r17/W3/dataset W2/dataset B2/dataset B3/dataset > merge.log 2>&1
THREADS=2 bash train.sh features-W3 1 /work/r17/W3/dataset --features-only
bash train.sh ftB 600 /work/r17/W3/dataset &
bash train.sh ftC 600 /work/r17/W2/dataset &
wait
