export PYTHONPATH=/tmp/site:$PWD
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
start=$(date +%s)
for v in env_runner_twice env env_nograph_runner measure_twice; do
  el=$(( $(date +%s) - start ))
  if [ $el -gt 380 ]; then echo "SKIP $v at ${el}s"; continue; fi
  echo "=== $v (t=${el}s)"
  timeout $(( 580 - el )) python results/memory_probe/memprobe.py $v 4096 2>&1 | grep -E "^(MEM|ALIVE|WARP|TORCH|SNAP|GRAPHS|STREAMS|SKIP|  [ 0-9]|  referrer|  warp array|no _cuda|Traceback|[A-Za-z]*Error)" | tee -a $OUT/memprobe.log
done
echo "total $(( $(date +%s) - start ))s"
