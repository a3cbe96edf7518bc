#!/usr/bin/env bash
# Rehearses the two-host deployment (docs/deployment.md, "Recipe: two hosts") on one machine:
# the plant, its ac3-bridge and the clients in one network namespace (the vehicle's host), the
# MPC, the agent and their ac3-bridge in another (the controllers' host), joined by a veth pair
# with addresses of their own, so that Zenoh runs over a real network stack and interface instead
# of 127.0.0.1. The link can be shaped with a token-bucket rate (tc tbf) in both directions.
#
#   sudo benches/two_hosts.sh [--mode lockstep|realtime] [--rate none|RATE] [--clients N]
#                             [--episodes N] [--scenario NAME] [--bin DIR] [--out DIR]
#                             [--outage-at-s T --outage-s D]
#
# RATE is a tc rate (`1mbit`, `64kbit`). With --outage-s, the link goes down T seconds after
# the first client starts (default 10), for D seconds (a cable pulled and put back). Each
# client is `ac3 run --attach --remote mpc,agent` (AC3MPC, the shipped policy); one JSON
# summary per episode goes to OUT/clientK.json, the services' and bridges' logs next to them,
# and one line per episode to stdout. Needs root, iproute2 and a build with the bridge:
# `cargo build --release --features bridge --bins`.
# Everything it creates (two namespaces, the veth pair, the processes, OUT/configs) is removed
# or stopped on exit, also on Ctrl-C; OUT keeps the logs.
set -euo pipefail

mode=lockstep rate=none clients=2 episodes=1 scenario=T3_V outage_at=10 outage=0
root=$(cd "$(dirname "$0")/.." && pwd)
bin=$root/target/release out=$root/runs/two_hosts
usage() { sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-2}"; }
fail() { echo "two_hosts.sh: $*" >&2; exit 2; }
while [ $# -gt 0 ]; do
  case $1 in -h|--help) ;; -*) [ $# -ge 2 ] || fail "$1 needs a value" ;; esac
  case $1 in
    --mode) mode=$2; shift 2 ;;
    --rate) rate=$2; shift 2 ;;
    --clients) clients=$2; shift 2 ;;
    --episodes) episodes=$2; shift 2 ;;
    --scenario) scenario=$2; shift 2 ;;
    --bin) bin=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --outage-at-s) outage_at=$2; shift 2 ;;
    --outage-s) outage=$2; shift 2 ;;
    -h|--help) usage 0 ;;
    *) echo "two_hosts.sh: unknown argument '$1'" >&2; usage ;;
  esac
done
case $mode in lockstep|realtime) ;; *) fail "--mode must be lockstep or realtime, not '$mode'" ;; esac
[[ $clients =~ ^[1-9][0-9]*$ ]] || fail "--clients must be a whole number >= 1, not '$clients'"
[[ $episodes =~ ^[1-9][0-9]*$ ]] || fail "--episodes must be a whole number >= 1, not '$episodes'"
[[ $outage_at =~ ^[0-9]+(\.[0-9]+)?$ ]] || fail "--outage-at-s must be a number of seconds >= 0, not '$outage_at'"
[[ $outage =~ ^[0-9]+(\.[0-9]+)?$ ]] || fail "--outage-s must be a number of seconds >= 0, not '$outage'"
[ "$(id -u)" = 0 ] || fail "needs root (it creates network namespaces with ip netns)"
command -v ip > /dev/null || fail "needs ip (iproute2)"
for b in ac3 ac3-plant ac3-mpc ac3-agent ac3-bridge; do
  [ -x "$bin/$b" ] || fail "$bin/$b is missing: cargo build --release --features bridge --bins (or --bin DIR)"
done
ckpt=$root/checkpoints/ac3mpc/final.safetensors
[ -f "$ckpt" ] || fail "$ckpt is missing"

veh=ac3veh$$ ctl=ac3ctl$$ if_veh=ac3v$$ if_ctl=ac3c$$
addr_veh=10.231.0.1 addr_ctl=10.231.0.2 instance=car1
# iceoryx2 domains of this run only, so that services of the machine itself are not touched.
pre_veh=veh$$_ pre_ctl=ctl$$_
cfg=  # set once this run has made its copy of the configs, which cleanup then removes
pids=()
cleanup() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2> /dev/null || true; done
  for _ in 1 2 3 4 5 6 7 8 9 10; do
    alive=0
    for p in "${pids[@]}"; do kill -0 "$p" 2> /dev/null && alive=1; done
    [ $alive = 0 ] && break
    sleep 0.5
  done
  for p in "${pids[@]}"; do
    kill -0 "$p" 2> /dev/null && { echo "two_hosts.sh: pid $p did not stop on SIGTERM within 5 s: killed" >&2; kill -KILL "$p"; }
  done
  # With every process of the run stopped, only each domain's global management segment is
  # left; the prefixes are this run's own.
  rm -f /dev/shm/"$pre_veh"* /dev/shm/"$pre_ctl"* /tmp/iceoryx2/"$pre_veh"* /tmp/iceoryx2/"$pre_ctl"*
  ip netns del "$veh" 2> /dev/null || true
  ip netns del "$ctl" 2> /dev/null || true
  if [ -n "$cfg" ]; then rm -rf "$cfg"; fi
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# OUT is replaced only when an earlier run of this script wrote it (its marker file).
if [ -e "$out" ] && [ -n "$(ls -A "$out")" ] && [ ! -f "$out/.two_hosts" ]; then
  fail "$out exists and was not written by this script: choose another --out"
fi
rm -rf "$out"; mkdir -p "$out"; touch "$out/.two_hosts"
cfg=$out/configs; cp -r "$root/configs" "$cfg"
# The shipped Zenoh files listen on and connect to 127.0.0.1; each host gets its own address.
sed -i "s#tcp/127.0.0.1:7447#tcp/$addr_veh:7447#; s#tcp/127.0.0.1:7448#tcp/$addr_ctl:7448#" \
  "$cfg/zenoh-plant.json5" "$cfg/zenoh-controllers.json5"
grep -q "$addr_veh:7447" "$cfg/zenoh-plant.json5" || fail "configs/zenoh-plant.json5 does not use tcp/127.0.0.1:7447"

ip netns add "$veh"; ip netns add "$ctl"
ip link add "$if_veh" type veth peer name "$if_ctl"
ip link set "$if_veh" netns "$veh"; ip link set "$if_ctl" netns "$ctl"
ip -n "$veh" addr add "$addr_veh/24" dev "$if_veh"; ip -n "$ctl" addr add "$addr_ctl/24" dev "$if_ctl"
for ns in "$veh" "$ctl"; do ip -n "$ns" link set lo up; done
ip -n "$veh" link set "$if_veh" up; ip -n "$ctl" link set "$if_ctl" up
if [ "$rate" != none ]; then
  ip netns exec "$veh" tc qdisc add dev "$if_veh" root tbf rate "$rate" burst 16kbit latency 200ms \
    || fail "tc tbf rate '$rate' refused (a tc rate such as 1mbit or 64kbit)"
  ip netns exec "$ctl" tc qdisc add dev "$if_ctl" root tbf rate "$rate" burst 16kbit latency 200ms
fi

common=(--config "$cfg" --instance "$instance")
# `ip netns exec` execs the program, so $! is the service's own pid (a shell function run in
# the background would be a subshell, and SIGTERM would stop the subshell, not the service).
in_ctl=(ip netns exec "$ctl") in_veh=(ip netns exec "$veh")
"${in_ctl[@]}" "$bin/ac3-mpc" "${common[@]}" --iox-prefix "$pre_ctl" --mode "$mode" > "$out/mpc.log" 2>&1 & pids+=($!)
"${in_ctl[@]}" "$bin/ac3-agent" "${common[@]}" --iox-prefix "$pre_ctl" --mode "$mode" --checkpoint "$ckpt" \
  > "$out/agent.log" 2>&1 & pids+=($!)
sleep 2
"${in_ctl[@]}" "$bin/ac3-bridge" "${common[@]}" --iox-prefix "$pre_ctl" --settings "$cfg/bridge-controllers.toml" \
  > "$out/bridge-controllers.log" 2>&1 & pids+=($!)
"${in_veh[@]}" "$bin/ac3-bridge" "${common[@]}" --iox-prefix "$pre_veh" --settings "$cfg/bridge.toml" \
  > "$out/bridge-plant.log" 2>&1 & pids+=($!)
sleep 3
"${in_veh[@]}" "$bin/ac3-plant" "${common[@]}" --iox-prefix "$pre_veh" --mode "$mode" > "$out/plant.log" 2>&1 & pids+=($!)
sleep 2

echo "mode $mode, link rate $rate, $clients client(s) x $episodes episode(s) of $scenario, load $(cut -d' ' -f1-3 /proc/loadavg)"
if [ "$outage" != 0 ]; then
  (
    sleep "$outage_at"
    ip -n "$veh" link set "$if_veh" down
    echo "link down at $(date +%T.%N | cut -c1-12) for $outage s"
    sleep "$outage"
    ip -n "$veh" link set "$if_veh" up
    echo "link up at $(date +%T.%N | cut -c1-12)"
  ) &
  pids+=($!)
fi
status=0
for k in $(seq 1 "$clients"); do
  rc=0
  # In the background and waited for, so that a SIGTERM to this script is handled at once
  # (bash runs a trap only after a foreground child has exited); cleanup stops the client.
  "${in_veh[@]}" "$bin/ac3" --config "$cfg" run --instance "$instance" --iox-prefix "$pre_veh" --attach \
    --remote mpc,agent --mode "$mode" --scenario "$scenario" --episodes "$episodes" --json \
    > "$out/client$k.json" 2> "$out/client$k.err" &
  client=$!
  pids+=($client)
  wait "$client" || rc=$?
  [ "$rc" = 0 ] || { status=1; echo "client $k: exit $rc (see $out/client$k.err)"; }
  python3 - "$out/client$k.json" "$k" << 'PY' || echo "client $k: no summary (see $out/client$k.err)"
import json, sys
for line in open(sys.argv[1]):
    if not line.startswith("{"):
        continue
    v = json.loads(line)
    f, e2e = v["fallbacks"], v["stages"]["e2e"]
    print(f"client {sys.argv[2]} episode {v['episode_id']}: {v['status']}, {v['steps']} steps, "
          f"hash {v['trajectory_hash']}, fallbacks mpc {f['mpc']} agent {f['agent']} "
          f"safe_stop {f['safe_stop']}, sequence errors {v['sequence_errors']}, "
          f"deadline misses {v['deadline_misses']}, e2e p50 {e2e['p50_us']:.0f} us "
          f"p99 {e2e['p99_us']:.0f} us max {e2e['max_us']:.0f} us")
PY
done
tx() { ip netns exec "$1" cat "/sys/class/net/$2/statistics/tx_bytes"; }
steps=$(cat "$out"/client*.json | python3 -c 'import json, sys; print(sum(json.loads(l)["steps"] for l in sys.stdin if l.startswith("{")))')
echo "link: $(tx "$veh" "$if_veh") B sent from the plant's host, $(tx "$ctl" "$if_ctl") B back, over $steps steps (start-up and Zenoh's keep-alives included)"
exit $status
