#!/usr/bin/env bash
# One GPU, one call (after the bundle is unpacked): train.py alone at 2×N envs (one GPU's default,
# graphed update and policy step), then two torchrun ranks of N envs each on the same GPU over gloo
# (train_shared_gpu.py: the sync check every 20 iterations), then the same two ranks over NCCL,
# which is expected to refuse two ranks on one device. Writes $OUT/run.log and $OUT/summary.json.
set -u
export PYTHONPATH=/tmp/site:$PWD
here=results/shared_gpu_ranks
n=${ENVS_PER_RANK:-4096}
its=${ITERATIONS:-60}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/run.log"
start=$(date +%s)
keep='shared-gpu|\[train\] (rank|task|done|it (1|10|20|40|60)/)|Synchroniz|Error|error|Trace|NCCL WARN'
step() {  # step NAME TIMEOUT COMMAND...
  local name=$1 limit=$2; shift 2
  local el=$(( $(date +%s) - start ))
  if [ $(( el + 30 )) -gt 585 ]; then echo "SKIP $name at ${el}s" | tee -a "$OUT/run.log"; return; fi
  [ $(( el + limit )) -gt 585 ] && limit=$(( 585 - el ))
  echo "=== $name (t=${el}s)" | tee -a "$OUT/run.log"
  timeout "$limit" "$@" 2>&1 | grep -E "$keep" | cut -c1-400 | tee -a "$OUT/run.log"
  echo "rc ${PIPESTATUS[0]}" | tee -a "$OUT/run.log"
}
step one_$((2 * n)) 300 python train.py task=confined_hier num_envs=$((2 * n)) max_iterations=$its \
  log_root=/tmp/runs/one run_name=one_$((2 * n))
SHARED_GPU_BACKEND=gloo step gloo_2x$n 300 torchrun --standalone --nproc_per_node=2 $here/train_shared_gpu.py \
  task=confined_hier num_envs=$n max_iterations=$its log_root=/tmp/runs/gloo run_name=gloo_2x$n
SHARED_GPU_BACKEND=nccl step nccl_2x$n 90 torchrun --standalone --nproc_per_node=2 $here/train_shared_gpu.py \
  task=confined_hier num_envs=$n max_iterations=5 log_root=/tmp/runs/nccl run_name=nccl_2x$n
echo "run directories (rank 0 alone writes one per run):" | tee -a "$OUT/run.log"
find /tmp/runs -mindepth 3 -maxdepth 3 -type d | sort | tee -a "$OUT/run.log"
python results/run_rows.py /tmp/runs "$OUT/summary.json" 2>&1 | tee -a "$OUT/run.log"
echo "total $(( $(date +%s) - start ))s" | tee -a "$OUT/run.log"
