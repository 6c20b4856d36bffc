# blind policies on the reporting scenes (0-10), as run: the sw3-lr1-200 pick's twin with and without its rotation, orbit;
# session 10's pick's full twin (its six numbers from selection/selection-sw10.json, step500)
cd /work/main
E="--scenes 11 --starts 10 --seconds 10 --resolution 168x294 --jobs 2 --batch 10 --no-progress --no-plots --no-constant"
pipeline evaluate --policy twin-norot=constant:0.02191,-0.28968,0.83367,0,0,0 \
  --policy twin=constant:0.02191,-0.28968,0.83367,0.00232,-0.01053,-0.00338 \
  --policy twin-yaw-only=constant:0.02191,-0.28968,0.83367,0,-0.01053,0 --policy orbit \
  --start-set obstacle-ahead $E --out /work/r11/report-twins-obstacle-ahead
pipeline evaluate --policy twin-norot=constant:0.02191,-0.28968,0.83367,0,0,0 --policy orbit \
  --start-set training $E --out /work/r11/report-twins-training
for SET in obstacle-ahead training; do
pipeline evaluate --policy step500-twin=constant:-0.05955,-0.48367,0.80086,0.00003,-0.00513,0.00067 \
  --start-set $SET $E --out /work/r11/report-s10twin-$SET
done
# cross-report pairs over the same deterministic starts
python docs/training-run/selection/pair_constant.py /work/r10/report-sw10-step500-obstacle-ahead/report.json /work/r11/report-s10twin-obstacle-ahead/report.json sw10-step500 step500-twin
python docs/training-run/selection/pair_constant.py /work/r10/report-sw10-step500-obstacle-ahead/report.json /work/r11/report-twins-obstacle-ahead/report.json sw10-step500 orbit
