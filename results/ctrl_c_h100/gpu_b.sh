# The shipped hierarchical policy on the GPU after today's changes, and one throughput row.
set -u
export PYTHONPATH=/tmp/site:$PWD
start=$(date +%s)
timeout 200 python benchmark.py checkpoint=pretrained/confined_hier/model_10150.pt device=cuda \
  out=$OUT/bench_10150_h100.json > $OUT/bench_10150.log 2>&1
echo "benchmark rc=$? at $(( $(date +%s) - start )) s"; tail -8 $OUT/bench_10150.log
timeout 330 python -m dexloco.throughput --num-envs 4096 --out $OUT/throughput_4096.json > $OUT/throughput.log 2>&1
echo "throughput rc=$? at $(( $(date +%s) - start )) s"; tail -6 $OUT/throughput.log
