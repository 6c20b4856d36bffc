cd /work/main
M=0.35071,-0.63091,-0.01559,0.00045,-0.00540,0.00171
for SET in obstacle-ahead training; do
.venv/bin/pipeline evaluate --policy step200-blind=constant:$M --no-constant --start-set $SET --scenes 11 --starts 10 --seconds 10 \
  --jobs 1 --no-progress --no-plots --out /work/r10/report-step200-blind-$SET > /work/r10/report-step200-blind-$SET.log 2>&1
done
grep -h collision /work/r10/report-step200-blind-*.log
