#!/usr/bin/env bash
# The recording's figures (docs/recording.md): bytes on disk, bytes per message, the logger's
# CPU time per 1 000 messages/s, and the peak RSS of the `finstack run` process (its merge and
# report read the whole recording).
#
#   benches/recording.sh FINSTACK CONFIG OUT_DIR [run options…]
#
# FINSTACK is the binary to measure (a build of another commit works too: the logger's CPU
# time is read from /proc while it runs, not from its report). Prints one JSON line.
set -euo pipefail
bin=$1 cfg=$2 out=$3
shift 3
rm -rf "$out"
watch_cpu() {
  # the fin-logger's utime+stime in clock ticks, last seen before it exits
  local last=0 pid=""
  while :; do
    if [ -z "$pid" ]; then
      pid=$(pgrep -n -x fin-logger || true)
    fi
    if [ -n "$pid" ] && [ -r "/proc/$pid/stat" ]; then
      local t
      t=$(awk '{print $14 + $15}' "/proc/$pid/stat" 2>/dev/null || echo "")
      [ -n "$t" ] && last=$t
    elif [ -n "$pid" ]; then
      break
    fi
    [ -f "$out.cpu.stop" ] && break
    sleep 0.2
  done
  echo "$last" > "$out.cpu"
}
rm -f "$out.cpu" "$out.cpu.stop"
watch_cpu &
watcher=$!
# a run with deadline misses still measures the recording
/usr/bin/time -f '%M' -o "$out.rss" "$bin" run --quiet --no-report --config "$cfg" --out "$out" "$@" > /dev/null || true
touch "$out.cpu.stop"
wait "$watcher"
ticks=$(cat "$out.cpu")
hz=$(getconf CLK_TCK)
bytes=$(find "$out" -name 'recording*.mcap' -printf '%s\n' | awk '{s += $1} END {print s}')
messages=$(python3 - "$out" <<'EOF'
import json, sys, glob, os
total = 0
for path in glob.glob(os.path.join(sys.argv[1], "**", "logger*.json"), recursive=True):
    r = json.load(open(path))
    total += sum(c["recorded"] for v in r["topics"].values() for c in v)
print(total)
EOF
)
duration=$(python3 -c "import tomllib,sys; c=tomllib.load(open(sys.argv[1],'rb')); print(c['loop']['duration_s'])" "$cfg")
python3 - <<EOF
import json
bytes, messages, ticks, hz, duration = $bytes, $messages, $ticks, $hz, $duration
cpu_s = ticks / hz
rate = messages / duration
print(json.dumps({
    "recording_bytes": bytes,
    "messages": messages,
    "bytes_per_message": round(bytes / messages, 2),
    "logger_cpu_s": cpu_s,
    "message_rate_per_s": round(rate),
    "logger_cpu_percent_per_1000_msg_s": round(100 * cpu_s / duration / (rate / 1000), 3),
    "run_peak_rss_mb": round(int(open("$out.rss").read().split()[-1]) / 1024, 1),
}))
EOF
