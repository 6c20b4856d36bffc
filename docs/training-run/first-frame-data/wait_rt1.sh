cd /work/r17
until grep -q rc= train-rt1c.log 2>/dev/null; do sleep 10; done
bash rt1_confirm.sh
