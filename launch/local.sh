#!/usr/bin/env bash
# N processes of one command on this machine, as one jax.distributed run:
#
#     bash launch/local.sh 2 .venv/bin/python experiments/generate.py --demo ...
#
# Each process gets SHAPEGEN_COORDINATOR (127.0.0.1 and a free port),
# SHAPEGEN_NUM_PROCESSES and SHAPEGEN_PROCESS_ID (shapegen_jax/utils/distributed.py reads
# them). Process i's output lines are prefixed with [i]. The run ends when every process
# has ended; if one fails, the others get LAUNCH_GRACE seconds (default 60) to stop by
# themselves (their watchdogs name the failed process), then they are killed by PID, as
# they are at the deadline LAUNCH_DEADLINE (seconds, default 7200) and when this script
# is interrupted. The exit code is the first failure's, else 0.
set -uo pipefail
if [ "$#" -lt 2 ] || ! [[ "$1" =~ ^[1-9][0-9]*$ ]]; then
  echo "usage: launch/local.sh N COMMAND [ARGS...]   (N processes, N >= 1)" >&2
  exit 2
fi
num="$1"; shift
deadline="${LAUNCH_DEADLINE:-7200}"
grace="${LAUNCH_GRACE:-60}"
port="$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')"
pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill -9 "$pid" 2>/dev/null; done
}
trap cleanup EXIT
trap 'exit 130' INT TERM
for ((i = 0; i < num; i++)); do
  ( export SHAPEGEN_COORDINATOR="127.0.0.1:$port" SHAPEGEN_NUM_PROCESSES="$num" SHAPEGEN_PROCESS_ID="$i"
    exec "$@" ) > >(sed -u "s/^/[$i] /") 2> >(sed -u "s/^/[$i] /" >&2) &
  pids+=("$!")
done
start=$SECONDS
failed_at=""
rc=0
finished=0
ended=()
while [ "$finished" -lt "$num" ]; do
  for i in "${!pids[@]}"; do
    [ -n "${ended[$i]:-}" ] && continue
    if ! kill -0 "${pids[$i]}" 2>/dev/null; then
      wait "${pids[$i]}" 2>/dev/null; code=$?
      ended[$i]=1; finished=$((finished + 1))
      if [ "$code" -ne 0 ] && [ "$rc" -eq 0 ]; then
        rc=$code; failed_at=$SECONDS
        echo "launch/local.sh: process $i exited with code $code" >&2
      fi
    fi
  done
  if [ $((SECONDS - start)) -ge "$deadline" ]; then
    echo "launch/local.sh: deadline of ${deadline} s reached; killing the processes" >&2
    exit 124
  fi
  if [ -n "$failed_at" ] && [ $((SECONDS - failed_at)) -ge "$grace" ]; then
    echo "launch/local.sh: the other processes did not stop within ${grace} s; killing them" >&2
    exit "$rc"
  fi
  sleep 0.2
done
wait
exit "$rc"
