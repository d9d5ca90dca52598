#!/usr/bin/env bash
# bash tools/dist_test.sh CONFIG CHECKPOINT NPROC [tools/test.py options]: tools/test.py in NPROC processes under
# torchrun (SparseDrive's script). Each rank runs whole scenes; rank 0 writes the one predictions file, identical to
# a one-process run. Score it afterwards with tools/score.py (--eval is refused here: it would score on every rank).
# PORT sets the rendezvous port (else torchrun --standalone picks a free one), PYTHON the interpreter.
set -euo pipefail
if [[ $# -lt 3 || "$1" == "-h" || "$1" == "--help" ]]; then
    echo "usage: bash tools/dist_test.sh CONFIG CHECKPOINT NPROC [tools/test.py options, e.g. --out PRED.json]"
    echo "runs: \$PYTHON -m torch.distributed.run --nproc_per_node=NPROC tools/test.py CONFIG CHECKPOINT ..."
    [[ $# -ge 1 && ( "$1" == "-h" || "$1" == "--help" ) ]] && exit 0 || exit 2
fi
for arg in "${@:4}"; do
    if [[ "$arg" == "--eval" ]]; then
        echo "tools/dist_test.sh: error: --eval: expected no --eval under several processes, found it;" \
             "score the predictions afterwards with python tools/score.py --pred PRED.json --gt DATA" >&2
        exit 2
    fi
done
CONFIG=$1
CHECKPOINT=$2
NPROC=$3
PYTHON=${PYTHON:-$(command -v python || command -v python3)}
if [[ -n "${PORT:-}" ]]; then RDZV=(--master_port="$PORT"); else RDZV=(--standalone); fi  # standalone: a free port
exec "$PYTHON" -m torch.distributed.run "${RDZV[@]}" --nproc_per_node="$NPROC" \
    "$(dirname "$0")/test.py" "$CONFIG" "$CHECKPOINT" "${@:4}"
