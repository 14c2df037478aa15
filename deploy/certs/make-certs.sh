#!/bin/sh
# A throw-away certificate authority with one router and one client certificate, for tests and a
# first set-up of deploy/zenoh/router-tls.json5, router-mtls.json5, client-tls.json5 and
# client-mtls.json5. For a lasting deployment use your organisation's CA; keep the *-key.pem
# files readable by the service user only.
#
#   deploy/certs/make-certs.sh OUT_DIR [ROUTER_NAME ...]
#
# OUT_DIR receives ca.pem, ca-key.pem, router.pem, router-key.pem, client.pem, client-key.pem.
# ROUTER_NAMEs are the DNS names or IP addresses under which clients reach the router; they go
# into the router certificate's subjectAltName, which clients check (verify_name_on_connect).
# localhost and 127.0.0.1 are always included. Default extra name: router.site.example.
# Environment: DAYS (validity, default 365), CLIENT_NAME (client common name, default
# magstep-client; an ACL subject can match it with cert_common_names).
set -eu

if [ $# -lt 1 ]; then
    echo "usage: $0 OUT_DIR [ROUTER_NAME ...]" >&2
    exit 2
fi
if ! command -v openssl >/dev/null 2>&1; then
    echo "$0: openssl not found (Debian/Ubuntu: apt-get install openssl)" >&2
    exit 1
fi

out=$1
shift
[ $# -gt 0 ] || set -- router.site.example
days=${DAYS:-365}
client_name=${CLIENT_NAME:-magstep-client}

mkdir -p "$out"
umask 077
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

san="DNS:localhost,IP:127.0.0.1"
for name in "$@"; do
    case $name in
        *[!0-9.]*) case $name in *:*) san="$san,IP:$name" ;; *) san="$san,DNS:$name" ;; esac ;;
        *) san="$san,IP:$name" ;;
    esac
done

key() {
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1" 2>/dev/null
}

key "$out/ca-key.pem"
cat >"$work/ca.ext" <<EXT
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
EXT
openssl req -new -key "$out/ca-key.pem" -subj "/CN=magstep test CA" -out "$work/ca.csr"
openssl x509 -req -in "$work/ca.csr" -signkey "$out/ca-key.pem" -days "$days" \
    -extfile "$work/ca.ext" -out "$out/ca.pem" 2>/dev/null

sign() { # name common_name extensions_file
    key "$out/$1-key.pem"
    openssl req -new -key "$out/$1-key.pem" -subj "/CN=$2" -out "$work/$1.csr"
    openssl x509 -req -in "$work/$1.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
        -CAcreateserial -CAserial "$work/ca.srl" -days "$days" -extfile "$3" \
        -out "$out/$1.pem" 2>/dev/null
}

cat >"$work/router.ext" <<EXT
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = serverAuth, clientAuth
subjectAltName = $san
EXT
sign router "$1" "$work/router.ext"

cat >"$work/client.ext" <<EXT
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = clientAuth
subjectAltName = DNS:$client_name
EXT
sign client "$client_name" "$work/client.ext"

chmod 644 "$out/ca.pem" "$out/router.pem" "$out/client.pem"
echo "certificates in $out: ca.pem router.pem router-key.pem client.pem client-key.pem"
echo "router names: $san"
