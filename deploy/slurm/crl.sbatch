#!/usr/bin/env bash
# A crl run on a Slurm allocation: the coordinator (with its router and the learner) on the
# first node, actors on the others: one `actor --connect` per node, which starts an actor
# process per CPU Slurm gives the task (each pinned, supervised). Submit from the checkout
# (built with `make release` on a shared file system, or at the same path on every node):
#
#   sbatch --nodes=3 deploy/slurm/crl.sbatch configs/quickstart.toml
#
# Requeued or restarted (`scontrol requeue`), the job resumes the same run: the run
# directory is named by the job name, and `--continue` picks the unfinished run up from its
# last stage. Actors need nothing beyond the checkout: they fetch the base policy by hash.
#SBATCH --job-name=crl
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --requeue
set -euo pipefail

CONFIG=${1:-configs/quickstart.toml}
CRL_HOME=${CRL_HOME:-${SLURM_SUBMIT_DIR:-$PWD}}
RUN_DIR=${CRL_RUN_DIR:-$CRL_HOME/runs/${SLURM_JOB_NAME:-crl}}
PORT=${CRL_PORT:-7447}
cd "$CRL_HOME"

mapfile -t NODES < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
HEAD=${NODES[0]}
echo "crl: coordinator on $HEAD:$PORT, actors on ${NODES[*]:1} (one process per CPU each), run $RUN_DIR"

srun --nodes=1 --ntasks=1 --nodelist="$HEAD" \
  target/release/coordinator start "$CONFIG" --listen "tcp/0.0.0.0:$PORT" --insecure --run-dir "$RUN_DIR" --actors 0 --continue &
COORDINATOR=$!

for node in "${NODES[@]:1}"; do
  srun --nodes=1 --ntasks=1 --nodelist="$node" \
    target/release/actor --connect "tcp/$HEAD:$PORT" --insecure --id "$node" &
done

# The run's end: actors hear Finished and exit; the coordinator's status is the job's.
wait "$COORDINATOR"
wait
