#!/usr/bin/env bash
# bash tools/dist_train.sh CONFIG NPROC [tools/train.py options]: tools/train.py in NPROC processes under torchrun
# (SparseDrive's script). PORT sets the rendezvous port (else torchrun --standalone picks a free one), PYTHON the
# interpreter. Each process trains on its shard of every batch; ddeval picks NCCL on GPUs and gloo on CPU.
set -euo pipefail
if [[ $# -lt 2 || "$1" == "-h" || "$1" == "--help" ]]; then
    echo "usage: bash tools/dist_train.sh CONFIG NPROC [tools/train.py options, e.g. --work-dir W]"
    echo "runs: \$PYTHON -m torch.distributed.run --nproc_per_node=NPROC tools/train.py CONFIG --launcher pytorch ..."
    [[ $# -ge 1 && ( "$1" == "-h" || "$1" == "--help" ) ]] && exit 0 || exit 2
fi
CONFIG=$1
NPROC=$2
PYTHON=${PYTHON:-$(command -v python || command -v python3)}
if [[ -n "${PORT:-}" ]]; then RDZV=(--master_port="$PORT"); else RDZV=(--standalone); fi  # standalone: a free port
exec "$PYTHON" -m torch.distributed.run "${RDZV[@]}" --nproc_per_node="$NPROC" \
    "$(dirname "$0")/train.py" "$CONFIG" --launcher pytorch "${@:3}"
