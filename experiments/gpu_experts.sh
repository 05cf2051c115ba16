#!/bin/bash
# Train the in-place, backward and fast experts one after another on one GPU, sharing compiled
# programs through JAX's persistent cache (the train iteration takes the env params as an argument,
# so the three gaits compile once). Usage: bash experiments/gpu_experts.sh OUT_DIR "in_place:250 backward:140"
# RESUME=1 continues each run in runs/<expert> from its (portable) checkpoint; INIT_DIR=D starts
# each expert's actor and normalizer from D/<expert>.npz (a longer run of a shipped expert);
# PRESET picks the train_expert preset (default gpu-small); ARGS adds train_expert flags (e.g. "--ppo.actor-lr 2e-4").
set -o pipefail
out=${1:?out dir}; plan=${2:-"in_place:250 backward:140 fast:140"}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/dass-mjx-jax-cache}
export JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=1 JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=0 PYTHONUNBUFFERED=1
mkdir -p "$out" runs
for item in $plan; do
  expert=${item%%:*}; budget=${item##*:}
  (while sleep 15; do cp runs/$expert/metrics.jsonl "$out/$expert-metrics.jsonl" 2>/dev/null; done) & watcher=$!
  python -m experiments.train_expert --expert "$expert" --preset "${PRESET:-gpu-small}" --out runs/$expert --time-budget-s "$budget" \
    --eval-every 0 --portable-checkpoints ${RESUME:+--resume} ${INIT_DIR:+--init-policy "$INIT_DIR/$expert.npz"} \
    --policy-out "$out/$expert.npz" $ARGS 2>&1 | grep -v -i warp | tail -c 1500 >> "${LOG:-$out/train.log}"
  kill $watcher; cp runs/$expert/metrics.jsonl "$out/$expert-metrics.jsonl"
done
