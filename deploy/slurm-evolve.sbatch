#!/usr/bin/env bash
# Slurm batch script: router + coordinator on the first node, one worker per core on every node.
# TEMPLATE: adjust the partition, sizes, paths and run settings.
#   sbatch deploy/slurm-evolve.sbatch runs/bundle.pt my-run
#SBATCH --job-name=dualm-evolve
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=12:00:00
#SBATCH --output=dualm-%j.out
set -euo pipefail

BUNDLE=${1:?usage: sbatch slurm-evolve.sbatch BUNDLE RUN}
RUN=${2:?usage: sbatch slurm-evolve.sbatch BUNDLE RUN}
DUALM=${DUALM:-$PWD/.venv/bin/dualm}
PORT=${PORT:-7447}
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
# The head node's address on the cluster network (the first one `hostname -I` lists there).
HEAD_ADDR=$(srun --overlap --nodes=1 --ntasks=1 -w "$HEAD" hostname -I | awk '{print $1}')
ENDPOINT="tcp/${HEAD_ADDR}:${PORT}"
echo "router and coordinator on $HEAD ($ENDPOINT)"

# Router on the head node; everyone else is its client.
srun --nodes=1 --ntasks=1 -w "$HEAD" --cpus-per-task=1 --overlap \
  "$DUALM" router --listen "$ENDPOINT" &
ROUTER=$!

# Coordinator on the head node (resumes the run if it has a checkpoint).
RESUME=()
[ -d "runs/$RUN/checkpoints" ] && RESUME=(--resume)
srun --nodes=1 --ntasks=1 -w "$HEAD" --cpus-per-task=1 --overlap \
  "$DUALM" coordinator --bundle "$BUNDLE" --run "$RUN" --connect "$ENDPOINT" ${RESUME[@]+"${RESUME[@]}"} &
COORD=$!

# One worker process per core on every node (the engine runs torch single-threaded).
# Steps share the allocation (--overlap, Slurm >= 20.11): router and coordinator are mostly idle.
# The head node keeps two cores for the router and the coordinator.
srun --overlap --nodes="$SLURM_JOB_NUM_NODES" --ntasks-per-node=1 --cpus-per-task="$SLURM_CPUS_PER_TASK" \
  bash -c 'n=$SLURM_CPUS_PER_TASK; [ "$(hostname)" = "'"$HEAD"'" ] && n=$((n - 2));
           trap "kill -TERM \$(jobs -p) 2>/dev/null; wait" TERM
           for i in $(seq 1 "$n"); do
             OMP_NUM_THREADS=1 "'"$DUALM"'" worker --connect "'"$ENDPOINT"'" --run "'"$RUN"'" --slots auto --id "$(hostname)-$i" &
           done; wait' &
WORKERS=$!

# The run ends when the coordinator stops (generations, target return or time budget); then the
# workers are stopped (srun forwards SIGTERM to its tasks). They are not --once: a worker cut off
# from the router for longer than Zenoh's 10 s lease must wait and rejoin, not exit. On scancel,
# Slurm sends SIGTERM: the coordinator writes its final checkpoint and the next job resumes.
wait "$COORD"
kill -TERM "$WORKERS" 2>/dev/null || true
wait "$WORKERS" || true
kill "$ROUTER" 2>/dev/null || true
wait "$ROUTER" 2>/dev/null || true
