#!/usr/bin/env sh
# Throwaway development PKI for zenoh TLS/mTLS: one CA, the router's server certificate and one client
# certificate per role (worker, publisher, monitor). Needs only the `openssl` CLI.
#
#   deploy/tls/gen-certs.sh [OUT_DIR] [ROUTER_NAMES]
#
# OUT_DIR defaults to deploy/tls/dev (git-ignored via .dockerignore/.gitignore rules: never commit keys).
# ROUTER_NAMES is a comma-separated SAN list for the router certificate; the default covers the compose
# service name and loopback: "DNS:router,DNS:localhost,IP:127.0.0.1". zenoh verifies the router's name on
# connect (verify_name_on_connect defaults to true), so every address clients dial must be listed.
#
# These are DEVELOPMENT certificates: a 30-day validity, keys readable by the container user (mode 0644,
# because compose bind-mounts secrets with the host file's owner and mode). For production use your own
# CA, keep keys at 0400 and owned by the uid that reads them (10001 in the fsd image).
set -eu
OUT=${1:-"$(dirname "$0")/dev"}
SAN=${2:-"DNS:router,DNS:localhost,IP:127.0.0.1"}
DAYS=30
mkdir -p "$OUT"
cd "$OUT"

openssl req -x509 -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days "$DAYS" \
  -subj "/CN=fsd-dev-ca" -keyout ca.key -out ca.pem \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null

issue() { # name subjectAltName extendedKeyUsage
  openssl req -new -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$1" \
    -keyout "$1.key" -out "$1.csr" 2>/dev/null
  printf 'basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\nextendedKeyUsage=%s\nsubjectAltName=%s\n' \
    "$3" "$2" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days "$DAYS" \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
  chmod 0644 "$1.key"
}

issue router "$SAN" serverAuth
for role in worker publisher monitor; do
  issue "$role" "DNS:$role" clientAuth
done
rm -f ca.srl
chmod 0600 ca.key
echo "wrote $(pwd): ca.pem router.{pem,key} worker.{pem,key} publisher.{pem,key} monitor.{pem,key}"
