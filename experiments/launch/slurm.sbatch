#!/bin/bash
# SLAP on several GPU hosts under SLURM: one task per host, each task sees all of its GPUs.
#
#     sbatch experiments/launch/slurm.sbatch base 'data=/data/slap/tfds,clip=/models/clip-vit-b32'
#
# Every task runs the same command. slapjax.train calls jax.distributed.initialize(), which
# reads the coordinator address, the process count and this process's id from SLURM's
# variables (SLURM_NTASKS > 1); each process then reads its own shard of the data and the
# batch (train.batch_size, global) is split over every GPU of every host. Checkpoints go to
# the shared workdir, written by process 0. `make install ACCEL=cuda` first, on a shared
# file system or on every host.
#SBATCH --job-name=slapjax
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=32
#SBATCH --time=04:00:00
#SBATCH --output=runs/slurm-%j.out

set -euo pipefail
EXP=${1:-base}
ARG=${2:-}
WORKDIR=${3:-runs/$EXP}
srun .venv/bin/python -m slapjax train --exp "$EXP" ${ARG:+--arg "$ARG"} --workdir "$WORKDIR"
