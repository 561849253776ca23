# Sourced by the deploy scripts: paths, the pid file, and waiting for the stack to come up.
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
RUN_DIR="${MOBIGRASP_RUN_DIR:-$root/run}"
PID_FILE="$RUN_DIR/supervisor.pid"
MG="$root/.venv/bin/mobigrasp"

running() { [ -f "$PID_FILE" ] && kill -0 "$(cat "$PID_FILE")" 2>/dev/null; }

# start_supervisor ARGS...: the supervisor in the background, its log in run/logs/supervisor.log
start_supervisor() {
  if running; then
    echo "mobigrasp is already running (supervisor pid $(cat "$PID_FILE")); ./deploy/down stops it"
    return 0
  fi
  mkdir -p "$RUN_DIR/logs"
  nohup "$MG" up --set "log_dir=\"$RUN_DIR/logs\"" "$@" >>"$RUN_DIR/logs/supervisor.log" 2>&1 </dev/null &
  echo $! >"$PID_FILE"
}

# wait_ready N: until N services answer in `mobigrasp status`, at most 60 s
wait_ready() {
  local want="$1" n=0
  for _ in $(seq 1 60); do
    running || { echo "the supervisor exited; see $RUN_DIR/logs/supervisor.log" >&2; return 1; }
    n=$("$MG" status --json --wait 1.2 2>/dev/null | "$root/.venv/bin/python" -c 'import json,sys; rows=json.load(sys.stdin); print(sum(1 for r in rows if r["alive"] and r["state"] not in ("unknown","starting") and r["service"] not in ("router","supervisor")))' 2>/dev/null || echo 0)
    [ "$n" -ge "$want" ] && return 0
  done
  echo "only $n of $want services came up in 60 s; logs in $RUN_DIR/logs" >&2
  return 1
}
