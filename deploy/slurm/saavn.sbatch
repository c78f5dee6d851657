#!/usr/bin/env bash
# One saavn run as one Slurm job (docs/deploy.md "Slurm"): `saavn up` (router, learner, evaluator) on the job's
# first node (the GPU node when the job asks for --gres=gpu), SAAVN_WORKERS sim workers as job steps spread over
# the job's nodes, joined with the run's own bundle (mutual TLS, certificates made in the run directory).
#
#   sbatch --nodes=3 --ntasks=5 deploy/slurm/saavn.sbatch           # 4 workers on nodes 2-3 (and 1 when alone)
#   SAAVN_STEPS=2000000 SAAVN_PRESET=heldout SAAVN_DATA_ROOT=/shared/data/heldout sbatch deploy/slurm/saavn.sbatch
#
# Preemption: the job asks Slurm for SIGUSR1 90 s before its time limit; then the learner checkpoints, the script
# requeues the job, and the next start continues the same run directory with --resume (version and step counters
# continue). `scontrol requeue`, `scancel` and preemption send SIGTERM: the learner checkpoints within KillWait
# (30 s by default) and a requeued job resumes the same way. A worker step that dies (node failure, `scancel
# JOB.STEP`) is started again; the job ends when the learner reaches SAAVN_STEPS and the final table is printed.
#
#SBATCH --job-name=saavn
#SBATCH --ntasks=3
#SBATCH --overcommit
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --signal=B:USR1@90
#SBATCH --output=saavn-%j.out
set -uo pipefail

: "${SAAVN_STEPS:=150000}"                 # environment steps to train
: "${SAAVN_PRESET:=tiny}"                  # training preset (tiny, heldout, paper)
: "${SAAVN_VARIANT:=saavn:PVC}"            # avn, saavn:PVC, saavn:P,V=0.1,C=person6, sa-mdp ...
: "${SAAVN_SEED:=0}"
: "${SAAVN_WORKERS:=$(( ${SLURM_NTASKS:-3} > 1 ? ${SLURM_NTASKS:-3} - 1 : 1 ))}"  # one task is saavn up's
: "${SAAVN_DATA_ROOT:=${SLURM_SUBMIT_DIR:-$PWD}/data/$SAAVN_PRESET}"  # on a file system every node sees
: "${SAAVN_MAKE_DATA:=1}"                  # 1: generate the preset's data at SAAVN_DATA_ROOT when missing
: "${SAAVN_RUN_DIR:=${SLURM_SUBMIT_DIR:-$PWD}/runs/slurm-${SLURM_JOB_ID:-local}}"  # kept across requeues
: "${SAAVN_PYTHON:=$( [ -x "${SLURM_SUBMIT_DIR:-.}/.venv/bin/python" ] && echo "${SLURM_SUBMIT_DIR:-.}/.venv/bin/python" || echo python3 )}"
: "${SAAVN_LISTEN_HOST:=$(hostname -I 2>/dev/null | awk '{print $1}')}"  # the first node's address workers reach
: "${SAAVN_PORT:=$(( 20000 + ${SLURM_JOB_ID:-0} % 20000 ))}"
: "${SAAVN_WORKER_ENVS:=}"                 # environments per worker (empty: the preset's)
: "${SAAVN_UP_ARGS:=}"                     # extra `saavn up` flags, e.g. "--eval-every 50 --set ppo.lr=5e-4"
: "${SAAVN_WORKER_SRUN_ARGS:=--overlap}"   # extra srun flags per worker step, e.g. "--cpus-per-task=8 --exclusive"
: "${SAAVN_METRICS_ADDR:=127.0.0.1}"      # 0.0.0.0: workers' metrics reachable from a Prometheus host
: "${SAAVN_RESTART_DELAY_S:=5}"

log() { echo "[saavn.sbatch $(date +%H:%M:%S)] $*"; }
restart=${SLURM_RESTART_COUNT:-0}
log "job ${SLURM_JOB_ID:-?} start ${restart} on $(hostname): run dir $SAAVN_RUN_DIR, $SAAVN_WORKERS worker step(s)," \
    "router $SAAVN_LISTEN_HOST:$SAAVN_PORT"
[ -n "$SAAVN_LISTEN_HOST" ] || { log "error: no address for the router (set SAAVN_LISTEN_HOST)"; exit 2; }
mkdir -p "$SAAVN_RUN_DIR"

up_args=(--preset "$SAAVN_PRESET" --variant "$SAAVN_VARIANT" --seed "$SAAVN_SEED" --steps "$SAAVN_STEPS"
         --out "$SAAVN_RUN_DIR" --data-root "$SAAVN_DATA_ROOT" --workers 0 --remote-workers "$SAAVN_WORKERS"
         --listen "$SAAVN_LISTEN_HOST:$SAAVN_PORT")
[ "$SAAVN_MAKE_DATA" = 1 ] && up_args+=(--make-data)
[ -n "$SAAVN_WORKER_ENVS" ] && up_args+=(--num-envs "$SAAVN_WORKER_ENVS")
[ -e "$SAAVN_RUN_DIR/checkpoint.pt" ] && up_args+=(--resume)  # a requeued job (or a resubmission) continues
# shellcheck disable=SC2206  # SAAVN_UP_ARGS is a flag list on purpose
up_args+=($SAAVN_UP_ARGS)

rm -f "$SAAVN_RUN_DIR/join.json"  # saavn up writes it anew once its router listens
"$SAAVN_PYTHON" -m services.app.cli up "${up_args[@]}" &
up_pid=$!

stopping=0
requeue=0
worker_pids=()
stop_all() {  # the learner checkpoints on SIGTERM; saavn up forwards it and waits for that
  stopping=1
  kill -TERM "$up_pid" 2>/dev/null
  for p in "${worker_pids[@]}"; do kill -TERM "$p" 2>/dev/null; done
}
trap 'log "SIGUSR1 (time limit near): checkpoint and requeue"; requeue=1; stop_all' USR1
trap 'log "SIGTERM: checkpoint and stop"; stop_all' TERM

for _ in $(seq 600); do
  [ -e "$SAAVN_RUN_DIR/join.json" ] && break
  kill -0 "$up_pid" 2>/dev/null || break
  sleep 0.5
done
if [ ! -e "$SAAVN_RUN_DIR/join.json" ]; then
  wait "$up_pid"; rc=$?
  log "error: saavn up exited ($rc) before its router listened (see $SAAVN_RUN_DIR/logs)"
  exit "$rc"
fi

nodes=${SLURM_JOB_NUM_NODES:-1}
worker_loop() {  # one worker step, started again whenever it dies before the run is done
  local i=$1 node=$(( nodes > 1 ? 1 + ($1 - 1) % (nodes - 1) : 0 )) n=0 rc spid=
  local args=(join "$SAAVN_RUN_DIR/join.json" --data-root "$SAAVN_DATA_ROOT" --workers 1
              --id-prefix "slurm${SLURM_JOB_ID:-0}-${restart}-w$i" --state-dir "$SAAVN_RUN_DIR/join/w$i"
              --metrics --metrics-addr "$SAAVN_METRICS_ADDR")
  [ "$SAAVN_MAKE_DATA" = 1 ] && args+=(--make-data)
  [ -n "$SAAVN_WORKER_ENVS" ] && args+=(--num-envs "$SAAVN_WORKER_ENVS")
  trap '[ -n "$spid" ] && kill -TERM "$spid" 2>/dev/null; exit 0' TERM  # srun passes TERM to its task
  while :; do
    # shellcheck disable=SC2086
    srun --ntasks=1 --nodes=1 --relative="$node" --job-name="saavn-worker-$i" $SAAVN_WORKER_SRUN_ARGS \
      "$SAAVN_PYTHON" -m services.app.cli "${args[@]}" &
    spid=$!
    wait "$spid"; rc=$?
    spid=
    [ "$rc" -eq 0 ] && { log "worker $i: the run reached its steps"; return 0; }
    n=$((n + 1))
    log "worker $i: step exited $rc (restart $n); starting it again in ${SAAVN_RESTART_DELAY_S} s"
    sleep "$SAAVN_RESTART_DELAY_S"
  done
}
for i in $(seq "$SAAVN_WORKERS"); do
  worker_loop "$i" &
  worker_pids+=($!)
done

# `wait` returns early when a trapped signal arrives: wait again until saavn up has really exited (checkpoint
# written), then end the worker loops
rc=0
while kill -0 "$up_pid" 2>/dev/null; do
  wait "$up_pid"; rc=$?
done
for p in "${worker_pids[@]}"; do kill -TERM "$p" 2>/dev/null; done
wait
if [ "$requeue" = 1 ] && [ -n "${SLURM_JOB_ID:-}" ]; then
  log "requeueing job $SLURM_JOB_ID (the next start resumes $SAAVN_RUN_DIR)"
  scontrol requeue "$SLURM_JOB_ID"
fi
log "saavn up exited $rc"
exit "$rc"
