#!/usr/bin/env bash
# Bring the four-site deployment of docs/deployment.md up or down (needs root and iproute2).
#
#   examples/deployment/sites.sh up [PREFIX]     network namespaces and links
#   examples/deployment/sites.sh down [PREFIX]   remove them, after stopping every process in
#                                                them (SIGTERM; SIGKILL after SITES_STOP_S, 10)
#   examples/deployment/sites.sh cut|heal SITE [PREFIX]   take a site's links down or up
#
# Sites are network namespaces PREFIX-depot, PREFIX-field, PREFIX-control and PREFIX-relay
# (PREFIX defaults to "cf", at most 8 characters), joined in a ring by veth pairs:
#
#   depot  10.78.1.1 ---- 10.78.1.2  relay  10.78.2.1 ---- 10.78.2.2  control
#   depot  10.78.3.1 ---- 10.78.3.2  field  10.78.4.1 ---- 10.78.4.2  control
#
# so depot and control are joined by two paths: through the relay, and through the field.
# Each site reaches only its neighbours; nothing is routed between links but by Zenoh.
set -euo pipefail
action=${1:?usage: sites.sh up|down [PREFIX] or sites.sh cut|heal SITE [PREFIX]}
if [[ $action == cut || $action == heal ]]; then
  site=${2:?which site}; p=${3:-cf}
else
  p=${2:-cf}
fi
[[ ${#p} -le 8 && $p =~ ^[a-z0-9]+$ ]] || { echo "sites.sh: PREFIX must be 1-8 of a-z 0-9" >&2; exit 2; }
# link: name "<a-site><b-site>" ends, subnet
LINKS=("depot relay 1" "relay control 2" "depot field 3" "field control 4")

ns() { echo "$p-$1"; }
ifname() { echo "$p${1:0:1}${2:0:1}"; }  # e.g. cfdr: depot's end of depot-relay

up() {
  for s in depot field control relay; do
    ip netns add "$(ns $s)"
    ip -n "$(ns $s)" link set lo up
  done
  for l in "${LINKS[@]}"; do
    read -r a b n <<<"$l"
    ip link add "$(ifname $a $b)" netns "$(ns $a)" type veth peer name "$(ifname $b $a)" netns "$(ns $b)"
    ip -n "$(ns $a)" addr add "10.78.$n.1/24" dev "$(ifname $a $b)"
    ip -n "$(ns $b)" addr add "10.78.$n.2/24" dev "$(ifname $b $a)"
    ip -n "$(ns $a)" link set "$(ifname $a $b)" up
    ip -n "$(ns $b)" link set "$(ifname $b $a)" up
  done
}

STOP_S=${SITES_STOP_S:-10}  # down: how long the sites' processes get to stop by themselves

running() {  # the pids given that have not ended (a zombie has: its parent reaps it)
  for pid in "$@"; do
    [[ -r /proc/$pid/status ]] && ! grep -q '^State:[[:space:]]*Z' "/proc/$pid/status" \
      2>/dev/null && echo "$pid"
  done
  return 0
}

down() {
  # Every process in the sites is asked to stop (SIGTERM: the recorder finishes its log, a
  # coordinator its recording, `agents` stops its robots), and given STOP_S seconds to;
  # only those still running then are killed.  SIGKILL at once left the log unfinished.
  local pids=() left=() i
  for s in depot field control relay; do
    if ip netns pids "$(ns $s)" >/dev/null 2>&1; then
      pids+=($(ip netns pids "$(ns $s)"))
    fi
  done
  if ((${#pids[@]})); then
    kill -TERM "${pids[@]}" 2>/dev/null || true
    for ((i = 0; i < STOP_S * 10; i++)); do
      left=($(running "${pids[@]}"))
      ((${#left[@]})) || break
      sleep 0.1
    done
    left=($(running "${pids[@]}"))
    if ((${#left[@]})); then
      echo "sites.sh: killing ${#left[@]} processes still running after ${STOP_S} s" >&2
      kill -9 "${left[@]}" 2>/dev/null || true
    fi
  fi
  for s in depot field control relay; do
    ip netns del "$(ns $s)" 2>/dev/null || true  # its veth ends go with it
  done
}

links_of() {  # the interfaces of site $1's links, in its namespace
  for l in "${LINKS[@]}"; do
    read -r a b n <<<"$l"
    [[ $a == "$1" ]] && echo "$(ifname $a $b)"
    [[ $b == "$1" ]] && echo "$(ifname $b $a)"
  done
}

case $action in
  up) up ;;
  down) down ;;
  cut) for i in $(links_of "$site"); do ip -n "$(ns $site)" link set "$i" down; done ;;
  heal) for i in $(links_of "$site"); do ip -n "$(ns $site)" link set "$i" up; done ;;
  *) echo "sites.sh: unknown action $action" >&2; exit 2 ;;
esac
