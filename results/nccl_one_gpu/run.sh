#!/usr/bin/env bash
# One GPU, one call (after the bundle is unpacked): the several-GPU PPO update on a one-rank NCCL
# group against rsl-rl's (tests/ppo_parity.py), then train.py's whole loop three ways at each
# size: the graphed update (one GPU's default), the same update op by op (train.ppo_update=eager,
# what every rank of several runs), and that op-by-op update on rsl-rl's distributed path over a
# one-rank NCCL group (train_one_rank.py). Writes $OUT/run.log and $OUT/summary.json.
set -u
export PYTHONPATH=/tmp/site:$PWD
here=results/nccl_one_gpu
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/run.log"
start=$(date +%s)
[ -n "${SKIP_REPORT:-}" ] || python -c "import json; from tests.ppo_parity import one_rank_report; print('REPORT', json.dumps(one_rank_report('cuda')))" \
  2>&1 | grep -E "^REPORT|Error|Traceback" | tee -a "$OUT/run.log"
for n in ${SIZES:-4096 8192}; do
  for v in ${VARIANTS:-nccl eager graphed}; do
    el=$(( $(date +%s) - start ))
    if [ $el -gt 470 ]; then echo "SKIP $v $n at ${el}s" | tee -a "$OUT/run.log"; continue; fi
    case $v in
      nccl) cmd=(python $here/train_one_rank.py) ;;
      eager) cmd=(python train.py train.ppo_update=eager) ;;
      graphed) cmd=(python train.py) ;;
    esac
    echo "=== $v $n (t=${el}s)" | tee -a "$OUT/run.log"
    timeout $(( 585 - el )) "${cmd[@]}" task=confined_hier num_envs=$n max_iterations=60 log_root=/tmp/runs/$v \
      run_name=${v}_$n 2>&1 | grep -E "one-rank|Synchroniz|\[train\] (task|done|it (1|10|30|60)/)|Error|Traceback" \
      | tee -a "$OUT/run.log"
  done
done
python results/run_rows.py /tmp/runs "$OUT/summary.json" 2>&1 | tee -a "$OUT/run.log"
echo "total $(( $(date +%s) - start ))s" | tee -a "$OUT/run.log"
