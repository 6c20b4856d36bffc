R=$1; K=$2; END=$3
last=""
while sleep 15; do
  s=$(python3 -c "import json;print(json.load(open('$R/checkpoint/checkpoint.json'))['step'])" 2>/dev/null)
  if [ -n "$s" ] && [ "$s" != "$last" ]; then sleep 3; rm -rf $K/step$s; mkdir -p $K; cp -r $R/checkpoint $K/step$s; last=$s; fi
  [ "$s" = "$END" ] && break
done
