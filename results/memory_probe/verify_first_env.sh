# On a CUDA host with the bundle unpacked (/tmp/site), kernels compiled afresh: is the first env
# of a process freed when dropped, the cycle collector off (first_env_pin.py), and does each size
# measured in one process read its memory as it does alone (in_process_sizes.py)? Writes
# $OUT/first_env.log; the log of the sixty-sixth session is first_env.log beside this script.
export PYTHONPATH=/tmp/site:$PWD
export WARP_CACHE_PATH=/tmp/warp-cache-fresh  # cold for the first process, warm after
log=$OUT/first_env.log
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee -a $log
start=$(date +%s)
echo "=== first env (t=0s)" | tee -a $log
timeout 300 python results/memory_probe/first_env_pin.py 4096 2>&1 | grep -E "^(PIN|Traceback|[A-Za-z]*Error)" | tee -a $log
el=$(( $(date +%s) - start ))
echo "=== sizes in one process (t=${el}s)" | tee -a $log
timeout $(( 570 - el )) python results/memory_probe/in_process_sizes.py 16384 8192 4096 2>&1 \
  | grep -E "^(SIZE|Traceback|[A-Za-z]*Error)" | tee -a $log
echo "total $(( $(date +%s) - start ))s" | tee -a $log
