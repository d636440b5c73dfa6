#!/bin/sh
# The part of the CI VM stage that runs INSIDE the vcan VM, in one boot (scripts/ci_vm_stage.py
# starts it through scripts/vcan_vm.py; the cwd is the repository, shared read-write).
#
#   sh scripts/ci_vm_guest.sh OUT     OUT: a directory relative to the repository
#
# 1. pytest -m socketcan tests/socketcan (the project's venv)  -> OUT/junit.xml, OUT/pytest.rc
# 2. candump -L vcan0 around a lockstep `hil run` over vcan0   -> OUT/vm-run/, OUT/hil-run.rc,
#                                                                  OUT/candump.log
# Every step runs even if an earlier one failed; the host judges the results. The capture is
# framed by marker frames on 0x7FF (not in the DBC): START (resent until it shows up) proves
# candump is listening before the run starts, END that it has written everything the run sent.
# Nothing here measures time: under software emulation it means nothing.
set -u
out=${1:?usage: ci_vm_guest.sh OUT}
py="$PWD/.venv/bin/python"  # absolute path: no shims, no PATH lookups (process starts are slow)
# numba: the host compiled every kernel for a generic CPU into the cache we see (ci_vm_stage.py)
export NUMBA_CPU_NAME=generic
mkdir -p "$out"
echo "[vm] kernel $(uname -r), up $(cut -d' ' -f1 /proc/uptime) s at the first command"

step() { echo "[vm] === $* ($(date -u +%T))"; }

# mark NAME DATA: put marker frame 7FF#DATA on vcan0 until candump has written it (~2 min at most)
mark() {
    i=0
    until grep -q "7FF#$2" "$out/candump.log" 2>/dev/null; do
        i=$((i + 1))
        [ "$i" -le 120 ] || { echo "[vm] candump never captured the $1 marker"; return 1; }
        if [ "$1" = START ] || [ "$i" -eq 1 ]; then cansend vcan0 "7FF#$2"; fi  # END: once
        sleep 1
    done
}

# The conformance suite's lockstep plant part over vcan0 (arming, loss and retransmission, every
# bad-input class): the whole suite did not fit in 15 min of software emulation (its scenarios
# run one after the other on one vcan0); it runs whole on hil_local in the host stage, and on
# vcan0 natively with `make test-socketcan`.
step "1. pytest -m socketcan tests/socketcan tests/conformance/test_plant_lockstep.py"
"$py" -m pytest -p no:cacheprovider -m socketcan tests/socketcan \
    tests/conformance/test_plant_lockstep.py -rs -v --junitxml="$out/junit.xml"
echo $? >"$out/pytest.rc"

step "2. candump -L vcan0 around hil run --mode lockstep --interface socketcan --channel vcan0"
candump -L vcan0 >"$out/candump.log" &
dump=$!
if mark START 5354415254; then  # resent until candump listens (its start is slow here)
    "$py" -m hil run --mode lockstep --interface socketcan --channel vcan0 \
        --controllers ofdesc --duration-s 0.5 --out "$out/vm-run" --no-plots
    echo $? >"$out/hil-run.rc"
fi
mark END 454E44  # once it is in the capture, so is everything the run sent before it
echo $? >"$out/candump.rc"
kill "$dump" 2>/dev/null
wait "$dump" 2>/dev/null
echo "[vm] captured $(wc -l <"$out/candump.log") frames"
step "done"
