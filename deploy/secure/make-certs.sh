#!/usr/bin/env bash
# A CA and the router's certificate for the secured deployment (OpenSSL).
#   make-certs.sh OUT_DIR NAME [NAME ...]   NAME: the router's host names and IP addresses
# Copy OUT_DIR/ca.pem to every host; OUT_DIR/router.key stays on the router.
set -euo pipefail
if [ $# -lt 2 ]; then
  echo "usage: $0 OUT_DIR NAME [NAME ...] (the router's host names / IP addresses)" >&2
  exit 2
fi
out=$1; shift
mkdir -p "$out"
san=""
for n in "$@"; do
  if [[ $n =~ ^[0-9.]+$ || $n == *:* ]]; then san+="IP:$n,"; else san+="DNS:$n,"; fi
done
openssl req -x509 -newkey rsa:2048 -nodes -days 825 -subj "/CN=selfcal CA" \
  -keyout "$out/ca.key" -out "$out/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=$1" -keyout "$out/router.key" -out "$out/router.csr" 2>/dev/null
openssl x509 -req -in "$out/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca.key" -CAcreateserial -days 825 \
  -extfile <(printf 'subjectAltName=%s\n' "${san%,}") -out "$out/router.pem" 2>/dev/null
rm -f "$out/router.csr" "$out/ca.srl"
chmod 600 "$out/ca.key" "$out/router.key"
echo "wrote $out/ca.pem, $out/router.pem, $out/router.key (for ${san%,})"
