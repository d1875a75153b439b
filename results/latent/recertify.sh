#!/usr/bin/env bash
# Session 20: the runs of record certified again with the new certificate design (one Gibbs draw per
# row and pass, so the Monte-Carlo correction counts cert_samples x rows terms; certify_on
# adapt+heldout). A second look at each run's meta-test tasks: every bound pays ln 2 for it (the
# choice "certify_on"), and the Half-Cheetah-Vel runs also pay the base preset's first picks on
# tasks 10-14 (ln 4 + ln 2), which their session-17 configs predate. Usage: recertify.sh RUNS_DIR
set -euo pipefail
RUNS=${1:?runs folder (holding cv-latent-s0 ...)}
LOOK="certify_on=2:second look at these meta-test tasks (session 20): the certificate design (one Gibbs draw per row, adapt+heldout) chosen after the first table"
FIRST=(--choice "lambda_ratio (first pick)=4:meta-test returns of cheetah-vel tasks 10-14 among {1, 8, 64, 512} (issue 4), before any validation grid"
       --choice "adapt_steps (first pick)=2:meta-test returns of cheetah-vel tasks 10-14 among {200, 2000} (issue 4), before any validation grid")
for run in cv-latent-s0 cv-latent-s1 cv-latent-s2; do
    pbomac certify "$RUNS/$run" --certify-on adapt+heldout --choice "$LOOK" "${FIRST[@]}" > "$RUNS/$run.recert.log" 2>&1
done
for run in cv100-latent-s0 mw-reach-latent-s0 ad-latent-s0 cd-latent-s0 prw200-latent-s0; do
    pbomac certify "$RUNS/$run" --certify-on adapt+heldout --choice "$LOOK" > "$RUNS/$run.recert.log" 2>&1
done
