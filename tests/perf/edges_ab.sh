#!/usr/bin/env bash
# The cycle with the bridge's SCADA and fleet edges busy, A/B (docs/PERFORMANCE.md):
# alternating runs of plant-emulator + rt-controller (--duration S, --skip-preflight)
#   A: no hmi-bridge;
#   B: hmi-bridge with its OPC UA server (one encrypted session, every variable
#      subscribed at 20 Hz and a read every 50 ms: tests/python/opcua_load.py) and its
#      MQTT publisher (Sparkplug B to a local mosquitto, a subscriber on spBv1.0/#).
# Prints one table row per run from the controller's summary, and the OPC UA client's
# read round trips. Needs release binaries (cargo build --release --bins), mosquitto,
# mosquitto_sub and a Python with tests/python/requirements.txt (PY=...).
# Usage: tests/perf/edges_ab.sh [PAIRS=2] [SECONDS=20]
set -euo pipefail
cd "$(dirname "$0")/../.."
PAIRS=${1:-2}
S=${2:-20}
PY=${PY:-${SHIELD_PYTHON:-python3}}
BIN=target/release
W=$(mktemp -d /tmp/edges-ab.XXXXXX)
export SHIELD_IPC_PREFIX=edgesab$$
UA_PORT=48455; MQ_PORT=18855; HTTP_PORT=18655
pids=()
cleanup() { for p in "${pids[@]:-}"; do kill "$p" 2>/dev/null || true; done; wait 2>/dev/null || true; }
trap cleanup EXIT

printf 'listener %s 127.0.0.1\nallow_anonymous true\npersistence false\n' "$MQ_PORT" > "$W/mosquitto.conf"
MOSQ=$(command -v mosquitto || echo /usr/sbin/mosquitto)
"$MOSQ" -c "$W/mosquitto.conf" > "$W/mosquitto.log" 2>&1 & pids+=($!)
sed -e 's/^enabled = false                # serve OPC UA/enabled = true/' \
    -e "s/^listen = \"127.0.0.1:4840\"/listen = \"127.0.0.1:$UA_PORT\"/" \
    config/default.toml > "$W/hmi.toml"
grep -q "^listen = \"127.0.0.1:$UA_PORT\"" "$W/hmi.toml"

row() { # label summary.json
  "$PY" - "$1" "$2" <<'PYEOF'
import json, sys
s = json.load(open(sys.argv[2]))
us = lambda k: f"{s[k] / 1000:.1f} us"
print(f"| {sys.argv[1]} | {s['cycles']} | {s['skipped_cycles']} | {s['overruns']} | "
      f"{us('wake_latency_p50_ns')} | {us('wake_latency_p99_ns')} | {us('wake_latency_p999_ns')} | "
      f"{s['wake_latency_max_ns'] / 1e6:.2f} ms |")
PYEOF
}

echo "$(date -u '+%Y-%m-%d %H:%M UTC'), load average $(cut -d' ' -f1-3 /proc/loadavg), ${S} s per run"
echo "| run | edges | cycles | skipped | overruns | wake p50 | wake p99 | wake p99.9 | wake max |"
echo "|---|---|---:|---:|---:|---:|---:|---:|---:|"
n=0
for i in $(seq "$PAIRS"); do
  for arm in idle busy; do
    n=$((n + 1))
    "$BIN/plant-emulator" --duration $((S + 6)) > "$W/emu$n.log" 2>&1 & emu=$!
    extra=()
    if [ "$arm" = busy ]; then
      "$BIN/hmi-bridge" --config "$W/hmi.toml" --listen 127.0.0.1:$HTTP_PORT \
        --mqtt-broker 127.0.0.1:$MQ_PORT > "$W/bridge$n.log" 2>&1 & br=$!
      extra=($br)
      for _ in $(seq 100); do (exec 3<>/dev/tcp/127.0.0.1/$UA_PORT) 2>/dev/null && break; sleep 0.1; done
      mosquitto_sub -p $MQ_PORT -t 'spBv1.0/#' > "$W/sub$n.bin" 2>&1 & sub=$!
      extra+=($sub)
      "$PY" tests/python/opcua_load.py --url "opc.tcp://127.0.0.1:$UA_PORT/" --pki "$W/opcua-pki" \
        --work "$W/client" --seconds "$S" > "$W/load$n.json" 2> "$W/load$n.err" & load=$!
      extra+=($load)
    fi
    "$BIN/rt-controller" run --duration "$S" --summary "$W/run$n.json" --skip-preflight > "$W/ctl$n.log" 2>&1
    row "$n" "$W/run$n.json" | sed "s/^| $n |/| $n | $arm |/"
    if [ "$arm" = busy ]; then
      wait "$load" || true
      kill "${extra[@]}" 2>/dev/null || true
      wait "${extra[@]}" 2>/dev/null || true
    fi
    wait "$emu" 2>/dev/null || true
  done
done
for f in "$W"/load*.json; do echo "OPC UA load $(basename "$f"): $(cat "$f")"; done
echo "MQTT bytes received by the subscriber: $(cat "$W"/sub*.bin | wc -c)"
echo "logs in $W"
