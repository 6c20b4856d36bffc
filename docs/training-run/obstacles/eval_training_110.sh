cd /work/main
.venv/bin/pipeline evaluate --policy dvgformer-rd=dvgformer:/work/r8/runs/dvgformer-rd/checkpoint \
  --policy dvgformer-rd-step200=dvgformer:/work/r8/ck200 --policy rt1-rd=rt1:/work/r8/runs/rt1-rd/checkpoint \
  --policy straight --start-set training --scenes 11 --starts 10 --seconds 10 --resolution 168x294 \
  --jobs 2 --batch 10 --no-progress --out /work/r8/eval-all-training-110
