# Sourced by the deploy scripts: paths, the pid file, and waiting for the stack to come up.
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
RUN_DIR="${MOBIGRASP_RUN_DIR:-$root/run}"
PID_FILE="$RUN_DIR/supervisor.pid"
MG="$root/.venv/bin/mobigrasp"
export MOBIGRASP_CONSOLE_STATE_DIR="${MOBIGRASP_CONSOLE_STATE_DIR:-$RUN_DIR/console}"  # its pairing codes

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

# secure_bus [--host NAME_OR_IP ...]: mutual TLS and the deny-by-default ACL on the bus
# (common/bus/access.py), with the certificates of run/security/<robot>/; `mobigrasp security
# init` makes them when there are none. Exports MOBIGRASP_SECURITY_DIR: every mobigrasp command
# started from here then joins over TLS (the tools as `tools`, `estop --release` as `operator`).
secure_bus() {
  local robot="${MOBIGRASP_ROBOT:-mg1}"
  export MOBIGRASP_SECURITY_DIR="${MOBIGRASP_SECURITY_DIR:-$RUN_DIR/security/$robot}"
  if [ ! -f "$MOBIGRASP_SECURITY_DIR/security.json" ]; then
    "$MG" security init --robot "$robot" --out "$MOBIGRASP_SECURITY_DIR" "$@" >/dev/null
    echo "certificates made in $MOBIGRASP_SECURITY_DIR (mobigrasp security check --dir $MOBIGRASP_SECURITY_DIR)"
  fi
  if ! "$MG" security check --robot "$robot" --dir "$MOBIGRASP_SECURITY_DIR" >/dev/null; then
    "$MG" security check --robot "$robot" --dir "$MOBIGRASP_SECURITY_DIR" >&2 || true
    echo "the certificates in $MOBIGRASP_SECURITY_DIR are not usable (above); mobigrasp security init --force replaces them" >&2
    return 1
  fi
  local host
  for host in "$@"; do
    [ "$host" = --host ] && continue
    "$root/.venv/bin/python" -c 'import json, sys; sys.exit(sys.argv[2] not in json.load(open(sys.argv[1]))["hosts"])' \
      "$MOBIGRASP_SECURITY_DIR/security.json" "$host" || {
      echo "the router's certificate in $MOBIGRASP_SECURITY_DIR does not name $host: mobigrasp security init --force --host $host (then export gpu-node again)" >&2
      return 1; }
  done
}

# console_codes: where the console is and how to log in (its pairing codes, written at its start)
console_codes() {
  local codes="$MOBIGRASP_CONSOLE_STATE_DIR/${MOBIGRASP_ROBOT:-mg1}.codes"
  for _ in $(seq 1 50); do [ -f "$codes" ] && break; sleep 0.1; done
  [ -f "$codes" ] || return 0
  "$root/.venv/bin/python" -c 'import json, sys; c = json.load(open(sys.argv[1])); print("console: {} (log in: operator code {}, viewer code {}; also in {})".format(c["url"], c["operator"], c["viewer"], sys.argv[1]))' "$codes"
}
