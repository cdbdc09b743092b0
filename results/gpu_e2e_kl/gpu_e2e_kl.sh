# confined_e2e from scratch on one card at 4096 envs: does desired_kl 0.02 beat the authors' 0.01
# at GPU batch, as it did for confined_hier? Trains one run per KL in $KLS side by side on the card
# (seed $SEED, IT iterations, checkpoints every 50; a later call with the same IT does nothing, a
# larger IT resumes each run from its last checkpoint), each cut with a checkpoint after MIN minutes
# of training (6 by default; a cold Warp cache adds 190-250 s of compiling first) or at STOP_AT.
# Then benchmarks, if BENCH=1, checkpoints CKS of these runs (seed $SEED, the KLs in $KLS) on the
# paper's 3000 trials.
# A variant: TAG names it (e2e_kl01_<TAG>_s<SEED>) and EXTRA holds its overrides, given at the
# fresh start only (a resume takes the checkpoint's config), e.g. TAG=gate
# EXTRA=rewards.air_time.params.min_speed_towards=0.1. KEEP lists further checkpoint numbers to
# bring back beside the last (e.g. KEEP=1500, for a CPU benchmark). While training, the card's
# clocks, power and use and the host's load average are sampled every 5 s into the logs' tarball
# (gpu_monitor.csv, loadavg.log), to tell a slow stretch's cause.
# STOP_AT (seconds since the epoch) is a deadline for the whole call: at that moment the runs are
# sent one Ctrl-C, which ends each after the iteration under way with a checkpoint, and a run
# whose start would leave under a minute before it is not started. Set it once at the top of a
# call, before the bundle is unpacked (`export STOP_AT=$(( $(date +%s) + 570 ))` for a 600 s call),
# and MIN (then 60 by default) matters no more: a cold host's compiling need not be guessed.
# Each segment logs to its own train_<run>[_r<iteration>].log, so that a run resumed on a warm
# host keeps its earlier segment's log; the end of the call prints each run's early signs
# (results/gpu_e2e_200m/signs.py) beside its last progress row. DEVICE and NUM_ENVS (cuda, 4096)
# let the script be tried on a CPU machine with a few envs.
set -u
export PYTHONPATH=/tmp/site:$PWD
R=/tmp/runs; L=/tmp/logs; mkdir -p $L; t0=$(date +%s); IT=${IT:-800}; SEED=${SEED:-0}
DEVICE=${DEVICE:-cuda}; NUM_ENVS=${NUM_ENVS:-4096}
if command -v nvidia-smi > /dev/null; then
  nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
  [ -s $L/gpu_monitor.csv ] && fmt=csv,noheader || fmt=csv   # one header over a warm host's calls
  nvidia-smi --query-gpu=timestamp,clocks.sm,clocks.mem,temperature.gpu,power.draw,utilization.gpu,memory.used \
    --format=$fmt -l 5 >> $L/gpu_monitor.csv 2>&1 & mon=$!
fi
(while :; do echo "$(date +%s) $(cat /proc/loadavg)"; sleep 5; done) >> $L/loadavg.log & load=$!
run_name() { echo e2e_kl${1#0.}${TAG:+_$TAG}_s$SEED; }
run_dirs() { ls -d $R/confined_e2e/*_$1 $R/confined_e2e/*_$1_r* 2>/dev/null; }  # a run's segments, oldest first
latest_dir() { run_dirs $1 | tail -1; }  # (timestamped names; _s1 does not match _s10)
run_logs() { ls $L/train_$1.log $L/train_$1_r*.log 2>/dev/null; }  # this host's segment logs of a run
last_ck() { ls $1/model_*.pt 2>/dev/null | awk -F'model_' '{print $NF + 0, $0}' | sort -n | tail -1 | cut -d' ' -f2; }
numbered_cks() { for d in $(run_dirs $1); do for i in $2; do [ -e $d/model_$i.pt ] && echo $d/model_$i.pt; done; done; }
# one Ctrl-C per run at STOP_AT, sent again only while its log has not acknowledged it (a run
# still compiling ignores it: a background job of a script starts with Ctrl-C ignored, and
# train.py takes it only once training has begun)
stop_at_deadline() {
  while [ $(date +%s) -lt $STOP_AT ]; do sleep 2; done  # short sleeps: none outlives the call
  echo "[gpu_e2e_kl] STOP_AT reached at $(date +%s): stopping the runs"
  while :; do
    alive=0
    for p in $pids; do
      kill -0 ${p%:*} 2>/dev/null || continue; alive=1
      grep -q "Ctrl-C: stopping" ${p#*:} || kill -INT ${p%:*}
    done
    [ $alive = 0 ] && break; sleep 5
  done
}
pids=""
for kl in ${KLS:-0.01 0.02}; do
  name=$(run_name $kl); d=$(latest_dir $name)
  if [ -n "${STOP_AT:-}" ] && [ $(( STOP_AT - $(date +%s) )) -lt 60 ]; then
    echo "[gpu_e2e_kl] $name not started: $(( STOP_AT - $(date +%s) )) s left before STOP_AT"; continue; fi
  min=${MIN:-$([ -n "${STOP_AT:-}" ] && echo 60 || echo 6)}
  args="task=confined_e2e num_envs=$NUM_ENVS device=$DEVICE log_root=$R seed=$SEED max_minutes=$min"
  if [ -z "$d" ]; then
    seg=$name; args="$args run_name=$name train.algorithm.desired_kl=$kl max_iterations=$IT ${EXTRA:-}"
  else ck=$(last_ck $d); n=${ck##*_}; n=${n%.pt}; [ $(( n + 1 )) -ge $IT ] && continue
    seg=${name}_r$n; args="$args run_name=$seg resume=$ck max_iterations=$(( IT - n - 1 ))"; fi
  echo "[gpu_e2e_kl] $seg started at $(date +%s)" >> $L/loadavg.log
  python train.py $args > $L/train_$seg.log 2>&1 & pids="$pids $!:$L/train_$seg.log"
done
[ -n "${STOP_AT:-}" ] && [ -n "$pids" ] && { stop_at_deadline & dog=$!; }
for p in $pids; do wait ${p%:*}; done
kill ${dog:-} ${mon:-} $load 2>/dev/null
for kl in ${KLS:-0.01 0.02}; do
  name=$(run_name $kl); d=$(latest_dir $name); [ -z "$d" ] && continue
  logs=$(run_logs $name)  # none where this call found the run already done
  if [ -n "$logs" ]; then
    grep -hE "^\[train\] (task|done|stop|Ctrl-C|max_minutes)|Error|Traceback" $logs | tail -4
    python results/gpu_e2e_200m/signs.py $logs | tail -n 1
  fi
  cp $d/progress.csv $OUT/progress_$name.csv  # the whole history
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
