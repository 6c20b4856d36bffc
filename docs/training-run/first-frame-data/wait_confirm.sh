cd /work/r17
until grep -q post-rc= post.log 2>/dev/null; do sleep 10; done
bash confirm.sh > confirm.log 2>&1
echo confirm-rc=$? >> confirm.log
