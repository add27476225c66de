#!/usr/bin/env bash
# Runs the EPICS example on loopback: starts the soft IOC (ipf_ioc.py) on 127.0.0.1 at a
# non-default Channel Access port, runs the C controller against it and stops the IOC by its PID.
# The IOC never outlives this script: an EXIT trap kills it, and the IOC itself dies with its
# parent (PR_SET_PDEATHSIG) and after --max-lifetime-s.
#
# usage: run_loop.sh --mode loop|no-ioc|kill-mid-run|freeze-mid-run --controller PATH --python PATH --lib PATH
#                    [--port N] [--seed N] [--kill-after-reading N] [--log DIR]
#                    [--retract SCREEN@READING] [--expect PATTERN] [-- CONTROLLER ARGS...]
#   loop          the closed loop; exits with the controller's status (and fails unless the
#                 controller's output matches every --expect PATTERN)
#   --retract     passed to the IOC: screen A-D retracted during that reading (repeatable)
#   no-ioc        no IOC at all: the controller must fail with exit 3 and say so, quickly
#   kill-mid-run  SIGKILL the IOC after reading N (default 4): the controller must exit 4 and say so
#   freeze-mid-run  SIGSTOP the IOC after reading N: its sockets stay open but nothing answers, so
#                 the controller must give up on its reading timeout with exit 5 and say so
set -u

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
mode="" controller="" python="" lib="" port=15064 seed=17 kill_after=4 log_dir=""
ioc_args=() expects=()
while [ $# -gt 0 ]; do
  case "$1" in
    --mode) mode="$2"; shift 2 ;;
    --controller) controller="$2"; shift 2 ;;
    --python) python="$2"; shift 2 ;;
    --lib) lib="$2"; shift 2 ;;
    --port) port="$2"; shift 2 ;;
    --seed) seed="$2"; shift 2 ;;  # the IOC's measurement noise
    --kill-after-reading) kill_after="$2"; shift 2 ;;
    --log) log_dir="$2"; shift 2 ;;
    --retract) ioc_args+=(--retract "$2"); shift 2 ;;
    --expect) expects+=("$2"); shift 2 ;;
    --) shift; break ;;
    *) echo "run_loop.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
[ -x "$controller" ] || { echo "run_loop.sh: --controller $controller is not executable" >&2; exit 2; }

# Loopback only, on ports no other CA user of this machine listens on. The repeater port moves
# too, so a caRepeater that libca may spawn never meets a production one.
export EPICS_CA_SERVER_PORT="$port" EPICS_CAS_SERVER_PORT="$port"
export EPICS_CA_REPEATER_PORT=$((port + 1))
export EPICS_CA_ADDR_LIST=127.0.0.1 EPICS_CA_AUTO_ADDR_LIST=NO
export DIFFMPC_LIB="$lib"

work="$(mktemp -d "${TMPDIR:-/tmp}/diffmpc_epics.XXXXXX")"
log_dir="${log_dir:-$work}"
mkdir -p "$log_dir"
ioc_log="$log_dir/ioc_${mode}.log"
ioc_pid=""

stop_ioc() {
  if [ -n "$ioc_pid" ] && kill -0 "$ioc_pid" 2>/dev/null; then
    kill -CONT "$ioc_pid" 2>/dev/null  # a frozen IOC cannot act on TERM
    kill -TERM "$ioc_pid" 2>/dev/null
    for _ in $(seq 50); do kill -0 "$ioc_pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$ioc_pid" 2>/dev/null
  fi
  [ -n "$ioc_pid" ] && wait "$ioc_pid" 2>/dev/null
  ioc_pid=""
}
cleanup() { stop_ioc; rm -rf "$work"; }
trap cleanup EXIT
trap 'exit 130' INT TERM

start_ioc() {
  [ -x "$python" ] || { echo "run_loop.sh: --python $python is not executable" >&2; exit 2; }
  # The server's settings go to the IOC only (libca would read the beacon list as addresses).
  EPICS_CAS_INTF_ADDR_LIST=127.0.0.1 EPICS_CAS_BEACON_ADDR_LIST=127.0.0.1 EPICS_CAS_AUTO_BEACON_ADDR_LIST=NO \
    "$python" "$here/ipf_ioc.py" --seed "$seed" --max-lifetime-s 300 ${ioc_args[@]+"${ioc_args[@]}"} >"$ioc_log" 2>&1 &
  ioc_pid=$!
  for _ in $(seq 300); do  # up to 30 s: the first import of softioc can be slow on a busy machine
    grep -q '^READY' "$ioc_log" && { sed 's/^/ioc: /' "$ioc_log"; return 0; }
    kill -0 "$ioc_pid" 2>/dev/null || break
    sleep 0.1
  done
  echo "run_loop.sh: the IOC did not come up; its log:" >&2
  sed 's/^/ioc: /' "$ioc_log" >&2
  exit 1
}

# Runs the controller with a hard wall-clock limit: a hang is a failure, never a stuck test.
run_controller() {
  timeout --kill-after=5 "$1" "$controller" "${@:2}" >"$work/out" 2>"$work/err"
  status=$?
  cat "$work/out"
  sed 's/^/controller stderr: /' "$work/err"
  [ "$status" -eq 124 ] || [ "$status" -eq 137 ] && echo "run_loop.sh: the controller hung (killed after $1 s)" >&2
  return "$status"
}

expect() {  # expect STATUS EXPECTED PATTERN WHAT
  if [ "$1" -ne "$2" ]; then echo "run_loop.sh: $4: exit $1, expected $2" >&2; return 1; fi
  if ! grep -q "$3" "$work/err"; then echo "run_loop.sh: $4: no message matching '$3'" >&2; return 1; fi
  echo "run_loop.sh: $4: exit $1 with a clear message, as expected"
}

case "$mode" in
  loop)
    start_ioc
    run_controller 300 "$@"
    status=$?
    [ "$status" -ne 0 ] && sed 's/^/ioc: /' "$ioc_log" | tail -20 >&2
    stop_ioc
    for pattern in ${expects[@]+"${expects[@]}"}; do
      grep -q "$pattern" "$work/out" || { echo "run_loop.sh: no output matching '$pattern'" >&2; exit 1; }
    done
    exit "$status"
    ;;
  no-ioc)
    start=$(date +%s)
    run_controller 30 --connect-timeout 2 "$@"
    status=$?
    expect "$status" 3 "no IOC answered" "no IOC" || exit 1
    elapsed=$(( $(date +%s) - start ))
    [ "$elapsed" -le 10 ] || { echo "run_loop.sh: giving up took $elapsed s" >&2; exit 1; }
    ;;
  kill-mid-run|freeze-mid-run)
    start_ioc
    timeout --kill-after=5 120 "$controller" "$@" >"$work/out" 2>"$work/err" &
    controller_pid=$!
    killed=0
    for _ in $(seq 1200); do
      if grep -q "^reading $kill_after\$" "$ioc_log"; then
        if [ "$mode" = kill-mid-run ]; then
          echo "run_loop.sh: SIGKILL to the IOC (pid $ioc_pid) after reading $kill_after"
          kill -KILL "$ioc_pid"; wait "$ioc_pid" 2>/dev/null; ioc_pid=""
        else
          echo "run_loop.sh: SIGSTOP to the IOC (pid $ioc_pid) after reading $kill_after"
          kill -STOP "$ioc_pid"
        fi
        killed=1
        break
      fi
      kill -0 "$controller_pid" 2>/dev/null || break
      sleep 0.02
    done
    wait "$controller_pid"
    status=$?
    cat "$work/out"
    sed 's/^/controller stderr: /' "$work/err"
    [ "$killed" -eq 1 ] || { echo "run_loop.sh: the controller ended before reading $kill_after" >&2; exit 1; }
    if [ "$mode" = kill-mid-run ]; then
      expect "$status" 4 "lost the IOC mid-run" "IOC killed mid-run" || exit 1
    else
      expect "$status" 5 "the IOC stopped answering" "IOC frozen mid-run" || exit 1
    fi
    ;;
  *) echo "run_loop.sh: --mode must be loop, no-ioc, kill-mid-run or freeze-mid-run" >&2; exit 2 ;;
esac
