# After the two fine-tunes (as run): closed loop on the fresh scenes 33-43 for step 600 of each, the L1 of ftB on W2,
# the first motion at held-out block starts, both start sets, then the blind twins
cd /work/main
V=/work/main/.venv/bin
R=/work/r17/runs
P="--policy ftB600-f50r=dvgformer-foresight-ramp:$R/ftB/steps/step000600@0.5 --policy ftC600-f50r=dvgformer-foresight-ramp:$R/ftC/steps/step000600@0.5"
fly() {  # SET TAG
  OMP_NUM_THREADS=1 $V/pipeline evaluate $P --no-constant --start-set $1 --scenes 11 --starts 10 --scene-offset 33 \
    --seconds 10 --resolution 168x294 --jobs 2 --batch 5 --no-progress --no-plots --out /work/r17/fresh-new-$2 > /work/r17/fresh-new-$2.log 2>&1
  echo "rc=$?" >> /work/r17/fresh-new-$2.log
}
OMP_NUM_THREADS=1 $V/pipeline reference-l1 --dataset /work/r17/W2/dataset --checkpoint $R/ftB/steps/step000600 \
  --out /work/r17/reference_l1-ftB-step600-W2.json > /work/r17/ref-ftB.log 2>&1 &
fly obstacle-ahead obst
wait
fly wall-ahead wall
for c in ftB ftC; do
  OMP_NUM_THREADS=2 $V/python /work/r17/samestart.py $R/$c/steps/step000600 /work/r17/B9 100 9 flyover,orbit,reveal,pan,follow_terrain,street 2>&1 | tail -n 2 > /work/r17/samestart-B9-$c-600.txt
done
