# the two selections as run (paths of this machine's run folders)
C=""; for s in 100 200 300 400 500 600 700 800 900; do C="$C step$s=/work/r9/keep/step$s"; done
pipeline select-checkpoint $C --out /work/r10/select-sw10 --scenes 11 --starts 5 --jobs 2 --batch 11 --no-progress
C=""; for s in 100 200 300 400 500 600 700 800 900 1000 1100 1200; do C="$C step$s=/work/r10/keep-metric/step$s"; done
C="$C hn-step400=/work/r10/runs/dvgformer-metric-hn/steps/step000400"
pipeline select-checkpoint $C --out /work/r10/select-metric --scenes 11 --starts 5 --jobs 2 --batch 11 --no-progress
