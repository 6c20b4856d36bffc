cd /work/main
for SET in obstacle-ahead training; do
.venv/bin/pipeline evaluate --policy hn-step400=dvgformer:/work/r10/runs/dvgformer-metric-hn/steps/step000400 --policy hn-step400-blind=constant:0.00353,-0.30803,0.93942,0.00066,-0.00375,-0.00137   --start-set $SET --scenes 11 --starts 10 --seconds 10 --jobs 1 --batch 10 --no-progress --no-plots --out /work/r10/report-hn400-$SET > /work/r10/report-hn400-$SET.log 2>&1
done
.venv/bin/pipeline reaction /work/r10/report-hn400-obstacle-ahead/report.json /work/r10/report-hn400-training/report.json --out /work/r10/reaction-hn400.json > /work/r10/reaction-hn400.log 2>&1
grep -h collision /work/r10/report-hn400-*.log
