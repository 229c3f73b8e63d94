#!/usr/bin/env bash
# HEALTHCHECK of the drsc images: GET /v2/health/live (or the path in $1) on the port of
# $DRSC_LISTEN. Uses bash's /dev/tcp so that the slim runtime image needs no curl or wget.
# Exit 0 on HTTP 200, 1 otherwise (nothing listening, timeout, any other status).
set -uo pipefail
listen=${DRSC_LISTEN:-127.0.0.1:8080}
port=${DRSC_HEALTH_PORT:-${listen##*:}}
host=${DRSC_HEALTH_HOST:-127.0.0.1}
path=${1:-/v2/health/live}
exec 3<>"/dev/tcp/$host/$port" || exit 1
printf 'GET %s HTTP/1.1\r\nHost: %s\r\nConnection: close\r\n\r\n' "$path" "$host" >&3
IFS= read -r -t "${DRSC_HEALTH_TIMEOUT:-3}" status <&3 || exit 1
exec 3<&-
status=${status%$'\r'}
[[ $status =~ ^HTTP/1\.[01]\ 200($|\ ) ]] || exit 1
