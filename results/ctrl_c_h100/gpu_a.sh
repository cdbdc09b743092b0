# Smoke of the sixty-ninth session's changes on the GPU path: a graphed run from scratch stopped
# by SIGINT (as Ctrl-C), its checkpoint benchmarked on the GPU.
set -u
export PYTHONPATH=/tmp/site:$PWD
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee $OUT/device.txt
R=/tmp/runs
start=$(date +%s)
timeout --preserve-status -k 60 -s INT 330 python train.py task=confined_hier num_envs=4096 log_root=$R \
  run_name=smoke max_iterations=100000 > $OUT/train_smoke.log 2>&1
echo "train rc=$? after $(( $(date +%s) - start )) s" | tee -a $OUT/device.txt
grep -E "^\[train\] (Ctrl-C|task|done)|saved model" $OUT/train_smoke.log | tail -5
grep -E "^\[train\] it " $OUT/train_smoke.log | tail -2
run=$(ls -d $R/confined_hier/*smoke | head -1)
ls $run | tail -4
cp $run/progress.csv $OUT/smoke_progress.csv
timeout 200 python benchmark.py checkpoint=$run device=cuda out=$OUT/bench_smoke.json > $OUT/bench_smoke.log 2>&1
echo "benchmark rc=$? at $(( $(date +%s) - start )) s"
tail -8 $OUT/bench_smoke.log
