# On a CUDA host with the bundle unpacked (/tmp/site), kernels compiled afresh: after make_env's
# collection of the cycles its build leaves, is the first env of a compiling process freed when
# dropped with the collector off? Writes $OUT/cold_first_env.log (cold_first_env.log beside this).
export PYTHONPATH=/tmp/site:$PWD
export WARP_CACHE_PATH=/tmp/warp-cache-cold
log=$OUT/cold_first_env.log
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee -a $log
start=$(date +%s)
timeout 400 python results/memory_probe/memprobe.py gc_effect_env 4096 2>&1 | grep -E "^(MEM|ALIVE|Traceback|[A-Za-z]*Error)" | tee -a $log
echo "total $(( $(date +%s) - start ))s" | tee -a $log
