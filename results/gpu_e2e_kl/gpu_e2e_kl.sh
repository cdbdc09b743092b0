# confined_e2e from scratch on one card at 4096 envs: does desired_kl 0.02 beat the authors' 0.01
# at GPU batch, as it did for confined_hier? Trains one run per KL in $KLS side by side on the card
# (seed $SEED, IT iterations, checkpoints every 50; a later call with the same IT does nothing, a
# larger IT resumes each run from its last checkpoint), each cut with a checkpoint after MIN minutes
# of training (a cold Warp cache adds ~190 s of compiling first). Then benchmarks, if BENCH=1,
# checkpoints CKS of these runs (seed $SEED, the KLs in $KLS) on the paper's 3000 trials.
# A variant: TAG names it (e2e_kl01_<TAG>_s<SEED>) and EXTRA holds its overrides, given at the
# fresh start only (a resume takes the checkpoint's config), e.g. TAG=gate
# EXTRA=rewards.air_time.params.min_speed_towards=0.1. KEEP lists further checkpoint numbers to
# bring back beside the last (e.g. KEEP=1500, for a CPU benchmark). While training, the card's
# clocks, power and use and the host's load average are sampled every 5 s into the logs' tarball
# (gpu_monitor.csv, loadavg.log), to tell a slow stretch's cause.
set -u
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/runs; L=/tmp/logs; mkdir -p $L; t0=$(date +%s); IT=${IT:-800}; SEED=${SEED:-0}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
[ -s $L/gpu_monitor.csv ] && fmt=csv,noheader || fmt=csv   # one header over a warm host's calls
nvidia-smi --query-gpu=timestamp,clocks.sm,clocks.mem,temperature.gpu,power.draw,utilization.gpu,memory.used \
  --format=$fmt -l 5 >> $L/gpu_monitor.csv 2>&1 & mon=$!
(while :; do echo "$(date +%s) $(cat /proc/loadavg)"; sleep 5; done) >> $L/loadavg.log & load=$!
run_name() { echo e2e_kl${1#0.}${TAG:+_$TAG}_s$SEED; }
run_dirs() { ls -d $R/confined_e2e/*_$1 $R/confined_e2e/*_$1_r* 2>/dev/null; }  # a run's segments, oldest first
latest_dir() { run_dirs $1 | tail -1; }  # (timestamped names; _s1 does not match _s10)
last_ck() { ls $1/model_*.pt 2>/dev/null | awk -F'model_' '{print $NF + 0, $0}' | sort -n | tail -1 | cut -d' ' -f2; }
numbered_cks() { for d in $(run_dirs $1); do for i in $2; do [ -e $d/model_$i.pt ] && echo $d/model_$i.pt; done; done; }
for kl in ${KLS:-0.01 0.02}; do
  name=$(run_name $kl); d=$(latest_dir $name)
  args="task=confined_e2e num_envs=4096 device=cuda log_root=$R seed=$SEED max_minutes=${MIN:-6}"
  if [ -z "$d" ]; then args="$args run_name=$name train.algorithm.desired_kl=$kl max_iterations=$IT ${EXTRA:-}"
  else ck=$(last_ck $d); n=${ck##*_}; n=${n%.pt}; [ $(( n + 1 )) -ge $IT ] && continue
    args="$args run_name=${name}_r$n resume=$ck max_iterations=$(( IT - n - 1 ))"; fi
  echo "[gpu_e2e_kl] $name started at $(date +%s)" >> $L/loadavg.log
  python train.py $args > $L/train_$name.log 2>&1 & pids="${pids:-} $!"
done
[ -n "${pids:-}" ] && wait $pids
kill $mon $load 2>/dev/null
for kl in ${KLS:-0.01 0.02}; do
  name=$(run_name $kl)
  grep -E "^\[train\] (task|done|stop)|Error|Traceback" $L/train_$name.log | tail -3
  d=$(latest_dir $name); cp $d/progress.csv $OUT/progress_$name.csv  # the whole history
  ck=$(last_ck $d); cp $ck $OUT/${name}_$(basename $ck)
  for k in $(numbered_cks $name "${KEEP:-}"); do cp $k $OUT/${name}_$(basename $k); done
  tail -n 1 $OUT/progress_$name.csv | cut -d, -f1-9
done
tar cJf $OUT/train_logs.tar.xz -C $L .   # $OUT takes 8 files: logs, 2 curves, 2 checkpoints, 3 bench
echo "training done at $(( $(date +%s) - t0 )) s"
if [ "${BENCH:-0}" = 1 ]; then
  ck=""
  for kl in ${KLS:-0.01 0.02}; do name=$(run_name $kl)
    for k in $(numbered_cks $name "${CKS:-}"); do ck="$ck checkpoint=$k"; done; done
  for kl in ${KLS:-0.01 0.02}; do  # a run directory stands for its latest checkpoint
    ck="$ck checkpoint=$(latest_dir $(run_name $kl))"; done
  python benchmark.py $ck device=cuda out=$OUT/bench_e2e_kl.json > /tmp/bench_e2e_kl.log 2>&1
  echo "benchmark rc=$? at $(( $(date +%s) - t0 )) s"; grep -v "^\[" /tmp/bench_e2e_kl.log | tail -n 25
fi
