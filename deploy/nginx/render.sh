#!/usr/bin/env bash
# Renders deploy/nginx/vla-grpc.conf.template for N vla-server replicas.
#
#   render.sh --listen HOST:PORT --replica HOST:PORT [--replica HOST:PORT ...]
#             [--access_log PATH] [--prefix DIR]
#
# Without --prefix: prints the http-context file (for /etc/nginx/conf.d/; access log
# /var/log/nginx/vla-grpc.access.log unless --access_log). With --prefix DIR: writes
# DIR/vla-grpc.conf and a standalone DIR/nginx.conf (foreground, pid, error log, temp files and
# access log all under DIR; worker processes run as the invoking user, root or not) and prints
# the command that runs it. Exits 2 on bad arguments.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
template="$here/vla-grpc.conf.template"

die() { echo "render.sh: $*" >&2; exit 2; }
# An address or path is pasted into the config: refuse what could end or open a directive.
check_word() {
  [[ -n "$2" && "$2" != *[[:space:]\;\{\}\'\"\\\$]* ]] || die "$1: bad value '$2'"
}

listen="" access_log="" prefix=""
replicas=()
while [[ $# -gt 0 ]]; do
  case "$1" in
    --listen) listen="${2-}"; shift 2 || die "--listen needs a value" ;;
    --replica) replicas+=("${2-}"); shift 2 || die "--replica needs a value" ;;
    --access_log) access_log="${2-}"; shift 2 || die "--access_log needs a value" ;;
    --prefix) prefix="${2-}"; shift 2 || die "--prefix needs a value" ;;
    -h|--help) sed -n '2,12p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) die "unknown argument '$1' (see --help)" ;;
  esac
done
check_word --listen "$listen"
[[ ${#replicas[@]} -gt 0 ]] || die "at least one --replica HOST:PORT"
for r in "${replicas[@]}"; do
  check_word --replica "$r"
  [[ "$r" == *:[0-9]* ]] || die "--replica $r: want HOST:PORT"
done
if [[ -n "$prefix" ]]; then
  mkdir -p "$prefix"
  prefix="$(cd "$prefix" && pwd)"
  check_word --prefix "$prefix"
  : "${access_log:=$prefix/access.log}"
fi
: "${access_log:=/var/log/nginx/vla-grpc.access.log}"
check_word --access_log "$access_log"

# fail_timeout: how long a replica that refused a connection is skipped before it is tried again.
servers=""
for r in "${replicas[@]}"; do
  servers+="    server $r max_fails=1 fail_timeout=5s;"$'\n'
done

render_fragment() {
  awk -v listen="$listen" -v servers="${servers%$'\n'}" -v alog="$access_log" '
    { gsub(/\{\{LISTEN\}\}/, listen); gsub(/\{\{ACCESS_LOG\}\}/, alog) }
    /^\{\{REPLICAS\}\}$/ { print servers; next }
    { print }' "$template"
}

if [[ -z "$prefix" ]]; then
  render_fragment
  exit 0
fi

render_fragment > "$prefix/vla-grpc.conf"
user_line=""
if [[ "$(id -u)" -eq 0 ]]; then user_line="user $(id -un) $(id -gn);"; fi
cat > "$prefix/nginx.conf" <<CONF
# Standalone nginx for the vla-server replicas (deploy/nginx/render.sh --prefix $prefix).
daemon off;
worker_processes 1;
$user_line
pid $prefix/nginx.pid;
error_log $prefix/error.log info;
events { worker_connections 1024; }
http {
    access_log off;  # the vla-grpc server logs to its own access log
    client_body_temp_path $prefix/tmp/client_body;
    proxy_temp_path $prefix/tmp/proxy;
    fastcgi_temp_path $prefix/tmp/fastcgi;
    uwsgi_temp_path $prefix/tmp/uwsgi;
    scgi_temp_path $prefix/tmp/scgi;
    include $prefix/vla-grpc.conf;
}
CONF
mkdir -p "$prefix/tmp"
echo "nginx -p $prefix -e $prefix/error.log -c $prefix/nginx.conf"
