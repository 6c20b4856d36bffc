cd /work/r17
until grep -q rc= train-ftB.log 2>/dev/null && grep -q rc= train-ftC.log 2>/dev/null; do sleep 15; done
bash post.sh > post.log 2>&1
echo post-rc=$? >> post.log
