#!/usr/bin/env bash
# Official TD-MPC2 timed beside ours on the CPU, in one sitting (bench/README.md). Official's code stays under /tmp and
# is never committed.
#
#   bash bench/official.sh setup GITDIR   clone official from GITDIR (a git snapshot of nicklashansen/tdmpc2) to
#                                         /tmp/official, patch it to run on the CPU (device, capturable Adam, buffer
#                                         storage; nothing it computes), make its venv
#   bash bench/official.sh run [FLAGS]    bench/speed.py with --official at sizes 1 and 5 (walker-run, default planner,
#                                         2 threads); FLAGS go to bench/speed.py (--compile, --sittings, --out, ...)
#
# Nothing else may run on the machine meanwhile: the numbers are ratios of medians taken minutes apart.
set -euo pipefail
cd "$(dirname "$0")/.."
official=/tmp/official venv=/tmp/official-venv

setup() {
    local src=${1:?usage: bash bench/official.sh setup GITDIR}
    [ -d "$official" ] || git clone -q "$src" "$official"
    cd "$official/tdmpc2"
    sed -i "s/torch.device('cuda:0')/torch.device('cpu')/g; s/device='cuda:0'/device='cpu'/g;
            s/capturable=True/capturable=False/g; s/WorldModel(cfg).to(self.device)/WorldModel(cfg)/" \
        tdmpc2.py common/buffer.py common/scale.py
    sed -i "s/mem_free, _ = torch.cuda.mem_get_info()/mem_free = 0/;
            s/storage_device = 'cuda:0' if 2.5\*total_bytes < mem_free else 'cpu'/storage_device = 'cpu'/" common/buffer.py
    if grep -n "cuda:0\|capturable=True\|mem_get_info" tdmpc2.py common/buffer.py common/scale.py; then
        echo "error: official's code has changed; patch the lines above by hand (bench/README.md)" >&2
        exit 1
    fi
    cd - > /dev/null
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    "$venv/bin/pip" install -q torch==2.13.0 mujoco==4.0.1 dm-control==1.0.52 numpy==2.4.6 tensordict torchrl \
        hydra-core omegaconf termcolor pandas
    echo "official TD-MPC2 $(git -C "$official" log --oneline -1) ready under $official"
}

run() {
    python bench/speed.py --sizes 1 5 --threads 2 --official "$official/tdmpc2" --official-python "$venv/bin/python" "$@"
}

case "${1:-}" in
    setup) shift && setup "$@" ;;
    run) shift && run "$@" ;;
    *) echo "usage: bash bench/official.sh setup GITDIR | run [bench/speed.py flags]" >&2; exit 2 ;;
esac
