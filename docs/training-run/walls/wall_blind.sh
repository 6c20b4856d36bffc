# blind policies on wall-ahead, reporting scenes 0-10, 110 starts: straight, orbit(s), constant, the two picks' twins,
# a sweep of constant turns (both ways) and climbs
cd /work/main
E="--scenes 11 --starts 10 --seconds 10 --resolution 168x294 --jobs 2 --no-progress --no-plots --no-constant"
P="--policy straight --policy orbit --policy orbit20=orbit:20 --policy constant"
P="$P --policy sw3lr1-twin=constant:0.02191,-0.28968,0.83367,0.00232,-0.01053,-0.00338"
P="$P --policy step500-twin=constant:-0.05955,-0.48367,0.80086,0.00003,-0.00513,0.00067"
for W in 0.005 0.0105 0.02 0.04; do
  P="$P --policy yaw+$W=constant:-0.0363,-0.2096,0.7912,0,$W,0 --policy yaw-$W=constant:-0.0363,-0.2096,0.7912,0,-$W,0"
done
P="$P --policy climb32=constant:-0.0363,-0.5,0.7912,0,0,0 --policy climb49=constant:-0.0363,-0.9,0.7912,0,0,0"
P="$P --policy climb32-yaw0.0105=constant:-0.0363,-0.5,0.7912,0,-0.0105,0"
OMP_NUM_THREADS=1 .venv/bin/pipeline evaluate $P --start-set ${SET:-wall-ahead} $E --out /work/r12/blind-${SET:-wall-ahead} > /work/r12/blind-${SET:-wall-ahead}.log 2>&1
