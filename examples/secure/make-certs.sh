#!/usr/bin/env bash
# A throwaway certificate authority and one certificate per sdnloop service, for the Zenoh TLS,
# mTLS and access-control examples in this folder.
#
#   examples/secure/make-certs.sh [OUT_DIR] [NAME...]
#
# OUT_DIR defaults to examples/secure/certs (git-ignored). NAMEs default to the services
#   router controller pathsim actuator plant recorder monitor
# Each NAME gets NAME.pem (certificate, common name = NAME) and NAME.key (PKCS#8 EC P-256 key),
# signed by ca.pem / ca.key. Every certificate carries serverAuth and clientAuth and the names
# localhost / 127.0.0.1, so any service may listen (peer or router) or connect (mTLS).
# An existing CA in OUT_DIR is reused, so new names can be added later; remove OUT_DIR to start over.
# These keys are for trying the examples: never commit them, never use them in production.
set -euo pipefail

here="$(cd "$(dirname "$0")" && pwd)"
out="${1:-$here/certs}"
shift || true
if [ "$#" -gt 0 ]; then names=("$@"); else names=(router controller pathsim actuator plant recorder monitor); fi
days="${SDNLOOP_CERT_DAYS:-30}"

command -v openssl >/dev/null 2>&1 || { echo "make-certs.sh: openssl not found" >&2; exit 1; }
mkdir -p "$out"
umask 077  # private keys readable by their owner only

if [ ! -f "$out/ca.pem" ] || [ ! -f "$out/ca.key" ]; then
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/ca.key" 2>/dev/null
  openssl req -x509 -new -key "$out/ca.key" -sha256 -days "$days" -subj "/CN=sdnloop example CA" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" \
    -out "$out/ca.pem"
fi

ext="$(mktemp)"
trap 'rm -f "$ext" "$out"/*.csr' EXIT
cat >"$ext" <<EXT
basicConstraints=critical,CA:FALSE
keyUsage=critical,digitalSignature,keyEncipherment
extendedKeyUsage=serverAuth,clientAuth
subjectAltName=DNS:localhost,IP:127.0.0.1
EXT

for name in "${names[@]}"; do
  case "$name" in
    ca|*/*|"") echo "make-certs.sh: bad certificate name '$name'" >&2; exit 2 ;;
  esac
  openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$out/$name.key" 2>/dev/null
  openssl req -new -key "$out/$name.key" -subj "/CN=$name" -out "$out/$name.csr"
  openssl x509 -req -in "$out/$name.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial \
    -days "$days" -sha256 -extfile "$ext" -out "$out/$name.pem" 2>/dev/null
done
rm -f "$out/ca.srl"
chmod 644 "$out"/*.pem
echo "certificates for: ${names[*]} in $out (CA: $out/ca.pem)"
