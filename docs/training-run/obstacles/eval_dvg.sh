cd /work/main
CK=/work/r8/runs/dvgformer-rd/checkpoint
/usr/bin/time -v .venv/bin/pipeline evaluate --policy dvgformer-rd=dvgformer:$CK --policy straight --policy orbit \
  --start-set obstacle-ahead --scenes 11 --starts 10 --seconds 10 --resolution 168x294 --jobs 2 --batch 10 \
  --no-progress --out /work/r8/eval-obstacle-ahead
