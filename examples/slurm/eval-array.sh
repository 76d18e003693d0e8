#!/usr/bin/env bash
# One shard of a dataset per Slurm array task; each writes its report, merged after by merge.sh.
#
#   DATASET=/data/mmvr WEIGHTS=model.safetensors sbatch --array=0-63 examples/slurm/eval-array.sh
#   sbatch --dependency=afterok:<that job id> --export=ALL,OUT=reports examples/slurm/merge.sh
#
# Environment: DATASET (required), WEIGHTS (default: the bundled demo model), OUT (the reports'
# folder, default `reports`), RAPTR_INFER (the binary, default `raptr-infer` on PATH).
#SBATCH --job-name=raptr-eval
#SBATCH --cpus-per-task=2
#SBATCH --output=raptr-eval-%A_%a.log
set -euo pipefail
: "${DATASET:?DATASET names the dataset folder}"
: "${SLURM_ARRAY_TASK_ID:?run as a job array: sbatch --array=0-N}"
: "${SLURM_ARRAY_TASK_COUNT:?run as a job array: sbatch --array=0-N}"
out=${OUT:-reports}
mkdir -p "$out"
weights=()
if [ -n "${WEIGHTS:-}" ]; then
    weights=(--weights "$WEIGHTS")
fi
"${RAPTR_INFER:-raptr-infer}" eval "$DATASET" "${weights[@]}" -q \
    --threads "${SLURM_CPUS_PER_TASK:-1}" \
    --shard "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT" \
    -o "$out/shard-$SLURM_ARRAY_TASK_ID.json"
