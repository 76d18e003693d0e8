#!/usr/bin/env bash
# Merges the reports of eval-array.sh's tasks (after all of them: --dependency=afterok:JOB):
# eval-merge refuses a missing shard, a shard twice, or a report of other data or settings.
#SBATCH --job-name=raptr-merge
#SBATCH --output=raptr-merge-%j.log
set -euo pipefail
out=${OUT:-reports}
"${RAPTR_INFER:-raptr-infer}" eval-merge "$out"/shard-*.json -o "$out/report.json"
