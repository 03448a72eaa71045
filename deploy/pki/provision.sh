#!/usr/bin/env bash
# Provision a bpicert /etc/bpicert tree: a CA, one certificate per role, the router's user
# dictionary with fresh random passwords, and the Zenoh configs with those passwords filled in.
#
#   deploy/pki/provision.sh OUT ROUTER_NAME [ROUTER_NAME...]
#
#   OUT          directory to create (must not exist); laid out like /etc/bpicert:
#                  OUT/tls/{ca,router,service,worker,operator,dashboard}.{pem,key}
#                  OUT/tls/ca.key
#                  OUT/zenoh-users.txt   OUT/zenoh/*.json5   OUT/bpicert.env
#   ROUTER_NAME  DNS names or IP addresses the clients (and the other site's router) dial;
#                they go into the router certificate's subjectAltName. The first one also
#                replaces the placeholder endpoint in the client configs.
#
# Keep OUT/tls/ca.key offline: it signs new certificates and is needed by no daemon. Copy to
# each host only what its daemons read (deploy/README.md, "What goes on which host").
# Needs openssl 1.1.1 or later.
set -euo pipefail

if [ $# -lt 2 ]; then
    sed -n '2,18p' "$0" >&2
    exit 2
fi
out=$1
shift
here=$(cd "$(dirname "$0")/.." && pwd)   # deploy/
[ -e "$out" ] && { echo "error: $out exists; refusing to overwrite credentials" >&2; exit 2; }
umask 077
mkdir -p "$out/tls" "$out/zenoh"

san_router=""
for name in "$@"; do
    if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then
        san_router+="IP:$name,"
    else
        san_router+="DNS:$name,"
    fi
done
san_router=${san_router%,}

days=825
openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/tls/ca.key" 2>/dev/null
openssl req -x509 -new -key "$out/tls/ca.key" -sha256 -days 3650 -subj "/O=bpicert/CN=bpicert CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/tls/ca.pem"

issue() {  # role, subjectAltName, extendedKeyUsage
    local role=$1 san=$2 eku=$3 ext
    ext=$(mktemp)
    printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=%s\nsubjectAltName=%s\n' \
        "$eku" "$san" >"$ext"
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/tls/$role.key" 2>/dev/null
    openssl req -new -key "$out/tls/$role.key" -subj "/O=bpicert/CN=bpicert-$role" -out "$out/tls/$role.csr"
    openssl x509 -req -in "$out/tls/$role.csr" -CA "$out/tls/ca.pem" -CAkey "$out/tls/ca.key" \
        -CAcreateserial -days "$days" -sha256 -extfile "$ext" -out "$out/tls/$role.pem" 2>/dev/null
    rm -f "$out/tls/$role.csr" "$ext"
}
# the router serves clients and dials the other site's router: both usages
issue router "$san_router" "serverAuth,clientAuth"
for role in service worker operator dashboard; do
    issue "$role" "DNS:bpicert-$role" "clientAuth"
done
rm -f "$out/tls/ca.srl"

endpoint="tls/$1:7447"
[[ $1 == *:* ]] && endpoint="tls/[$1]:7447"
: >"$out/zenoh-users.txt"
for role in worker operator service dashboard router; do
    password=$(openssl rand -hex 24)
    printf '%s:%s\n' "$role" "$password" >>"$out/zenoh-users.txt"
    declare "pw_$role=$password"
done
for src in "$here"/zenoh/*.json5; do
    dst="$out/zenoh/$(basename "$src")"
    sed -e "s|CHANGE-ME-worker-password|$pw_worker|" \
        -e "s|CHANGE-ME-operator-password|$pw_operator|" \
        -e "s|CHANGE-ME-service-password|$pw_service|" \
        -e "s|CHANGE-ME-dashboard-password|$pw_dashboard|" \
        -e "s|CHANGE-ME-router-password|$pw_router|" \
        -e "s|tls/router.bpicert.internal:7447|$endpoint|" \
        "$src" >"$dst"
done
sed -e "s|^BPICERT_CONNECT=.*|BPICERT_CONNECT=$endpoint|" "$here/systemd/bpicert.env" >"$out/bpicert.env"
chmod 0644 "$out/tls/"*.pem "$out/bpicert.env"
echo "provisioned $out (router names: $*)"
