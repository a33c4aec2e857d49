#!/usr/bin/env bash
# Make a throw-away test CA and certificates for Zenoh over TLS (not for production keys).
#
#   deploy/tls/make-test-ca.sh OUT_DIR [CLIENT_NAME ...]
#
# Writes OUT_DIR/ca.pem (+ ca.key), OUT_DIR/router.pem + router.key for the router, and for each
# CLIENT_NAME (default: sim bridge scanner optimizer operator monitor) NAME.pem + NAME.key with
# CN=NAME, so an access-control config can match the role by `cert_common_names` under mutual TLS.
# The router certificate is valid for localhost, 127.0.0.1 and every name/IP in ROUTER_SANS
# (comma-separated, e.g. ROUTER_SANS="DNS:mannequin-router.lab,IP:192.168.10.2").
# Needs openssl (Debian package `openssl`). DAYS (default 30) sets the validity.
set -euo pipefail
out=${1:?usage: make-test-ca.sh OUT_DIR [CLIENT_NAME ...]}
shift
clients=("$@")
[ ${#clients[@]} -eq 0 ] && clients=(sim bridge scanner optimizer operator monitor)
days=${DAYS:-30}
sans="DNS:localhost,IP:127.0.0.1${ROUTER_SANS:+,$ROUTER_SANS}"
command -v openssl >/dev/null || { echo "make-test-ca.sh: openssl is missing (apt-get install openssl)" >&2; exit 1; }
mkdir -p "$out"
umask 077
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$days" \
    -subj "/CN=mannequin test CA" -keyout "$out/ca.key" -out "$out/ca.pem" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

leaf() {  # name, extensions
    local name=$1 ext=$2
    openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$name" \
        -keyout "$tmp/$name.key" -out "$tmp/$name.csr" 2>/dev/null
    printf '%s\n' "$ext" > "$tmp/$name.ext"
    openssl x509 -req -in "$tmp/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
        -CAserial "$tmp/ca.srl" -days "$days" -extfile "$tmp/$name.ext" -out "$out/$name.pem" 2>/dev/null
    # PKCS#8 keys: what rustls (inside Zenoh) reads without surprises
    openssl pkcs8 -topk8 -nocrypt -in "$tmp/$name.key" -out "$out/$name.key"
}

leaf router "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=$sans"
for name in "${clients[@]}"; do
    leaf "$name" "basicConstraints=CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=clientAuth
subjectAltName=DNS:$name"
done
chmod 644 "$out"/*.pem
echo "make-test-ca.sh: CA and certificates in $out (router: $sans; clients: ${clients[*]})"
