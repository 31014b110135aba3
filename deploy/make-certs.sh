#!/usr/bin/env bash
# Make a private CA and a router certificate for the TLS configs (deploy/tls-*.json5).
#
#   deploy/make-certs.sh OUT_DIR [NAME_OR_IP ...]
#
# OUT_DIR gets ca.pem / ca-key.pem (the CA: copy ca.pem to every node, keep ca-key.pem offline)
# and router-cert.pem / router-key.pem (the router only). The router certificate is valid for
# localhost, 127.0.0.1 and ::1 (loopback tests) plus every NAME_OR_IP given (the router's host
# names and cluster addresses). Needs openssl; overwrites nothing that exists.
set -euo pipefail
out=${1:?usage: make-certs.sh OUT_DIR [NAME_OR_IP ...]}
shift
mkdir -p "$out"
for f in ca.pem ca-key.pem router-cert.pem router-key.pem; do
  if [ -e "$out/$f" ]; then echo "make-certs.sh: $out/$f exists; not overwriting" >&2; exit 2; fi
done
san="DNS:localhost,IP:127.0.0.1,IP:::1"
for name in "$@"; do
  if [[ $name =~ ^[0-9.]+$ || $name == *:* ]]; then san="$san,IP:$name"; else san="$san,DNS:$name"; fi
done
umask 077
openssl req -x509 -newkey rsa:2048 -nodes -days 3650 -subj "/CN=dualm-ca" \
  -keyout "$out/ca-key.pem" -out "$out/ca.pem" 2>/dev/null
openssl req -newkey rsa:2048 -nodes -subj "/CN=dualm-router" \
  -keyout "$out/router-key.pem" -out "$out/router.csr" 2>/dev/null
printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n' \
  "$san" > "$out/router.ext"
openssl x509 -req -in "$out/router.csr" -CA "$out/ca.pem" -CAkey "$out/ca-key.pem" \
  -CAcreateserial -days 825 -extfile "$out/router.ext" -out "$out/router-cert.pem" 2>/dev/null
rm -f "$out/router.csr" "$out/router.ext" "$out/ca.srl"
chmod 644 "$out/ca.pem" "$out/router-cert.pem"
echo "make-certs.sh: CA and router certificate in $out (names: $san)"
