# On a CUDA host with the bundle unpacked (/tmp/site): is a dropped env, runner or graphed PPO
# freed by reference counting alone, and do the graphed update and env step still compute and run
# as before? Writes $OUT/verify.log and $OUT/throughput_4096.json; the log of the sixty-sixth
# session is verify_weak_refs.log beside this script.
export PYTHONPATH=/tmp/site:$PWD
log=$OUT/verify.log
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee -a $log
start=$(date +%s)
pat="^(MEM|ALIVE|no _cuda|Traceback|[A-Za-z]*Error)"
for v in gc_effect_env gc_effect; do
  echo "=== $v (t=$(( $(date +%s) - start ))s)" | tee -a $log
  timeout 300 python results/memory_probe/memprobe.py $v 4096 2>&1 | grep -E "$pat" | tee -a $log
done
echo "=== ppo (t=$(( $(date +%s) - start ))s)" | tee -a $log
timeout 150 python - <<'PY' 2>&1 | grep -E "^(PARITY|AFTER|Traceback|[A-Za-z]*Error)" | tee -a $log
import json
from rsl_rl.utils import CudaGraphCallable
import dexloco.ppo as P
from tests.ppo_parity import allocated_after_dropping, cuda_report
r = cuda_report()
print("PARITY", json.dumps({k: r[k] for k in ("eager_vs_rsl_rl", "graph_vs_rsl_rl", "graph_active", "graph_failed",
                                               "act_graph_active", "act_failed", "eager_minibatch_reads_host")}))
mb = lambda runs: [round(b / 2**20, 2) for b in runs]
print("AFTER_DROPPING now, no gc (MB):", mb(allocated_after_dropping(4)))
print("AFTER_DROPPING now, gc each (MB):", mb(allocated_after_dropping(4, collect=True)))
P._graph_callable = lambda method, device: CudaGraphCallable(method, str(device))  # before: own stream, strong method
print("AFTER_DROPPING before, no gc (MB):", mb(allocated_after_dropping(4)))
print("AFTER_DROPPING before, gc each (MB):", mb(allocated_after_dropping(4, collect=True)))
PY
el=$(( $(date +%s) - start ))
echo "=== throughput (t=${el}s)" | tee -a $log
if [ $el -lt 420 ]; then
  timeout $(( 570 - el )) python -m dexloco.throughput --task confined_hier --num-envs 4096 \
    --out $OUT/throughput_4096.json 2>&1 | tail -8 | tee -a $log
else
  echo "SKIP throughput at ${el}s" | tee -a $log
fi
echo "total $(( $(date +%s) - start ))s" | tee -a $log
