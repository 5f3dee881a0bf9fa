#!/bin/sh
# The daemon's protocol from a shell: newline-delimited JSON on a Unix socket, nothing
# tactedge-specific needed (socat + jq; any language with sockets and JSON does the same).
#
#   sh examples/daemon_shell.sh [SOCKET]        # default: /run/tactedge/tactedge.sock
set -eu
SOCK="${1:-${TACTEDGE_SOCKET:-/run/tactedge/tactedge.sock}}"

# One request, one reply: the daemon's status. Subscribing to nothing first keeps the
# events away, so the connection goes quiet after the replies and socat ends 0.5 s later.
printf 'subscribe {"events": []}\nstatus\n' | socat -t 0.5 - "UNIX-CONNECT:$SOCK" \
  | jq -c 'select(.request == "status") | .status
           | {connected: .source.connected, frame_rate_hz, clients: .clients.connected, model}'

# Live labels, one per line, until Ctrl-C.
echo 'subscribe {"events": ["prediction"]}' | socat -t 1000000 - "UNIX-CONNECT:$SOCK" \
  | jq -r --unbuffered 'select(.event == "prediction") | "\(.seq) \(.label // "-") \(.confidence)"'
