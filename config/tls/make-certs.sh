#!/usr/bin/env bash
# Make a small PKI for the radio link: one CA, a station router certificate and
# one client certificate per unit (its common name is the unit id, which the
# station's access control can match with cert_common_names).
#   config/tls/make-certs.sh OUTDIR [unit...]      (default units: unit1)
set -euo pipefail
out=${1:?usage: make-certs.sh OUTDIR [unit...]}; shift || true
units=("${@:-unit1}")
mkdir -p "$out"
cd "$out"
openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -days 3650 \
  -subj "/CN=d2s2-ca" -keyout ca.key -out ca.pem 2>/dev/null
issue() {  # name, subjectAltName
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes -subj "/CN=$1" \
    -keyout "$1.key" -out "$1.csr" 2>/dev/null
  printf 'subjectAltName=%s\nextendedKeyUsage=serverAuth,clientAuth\n' "$2" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -days 825 \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
issue station "DNS:localhost,DNS:station,IP:127.0.0.1"
made=(ca.pem station.pem station.key)
for unit in "${units[@]}"; do
  issue "$unit" "DNS:$unit"
  made+=("$unit.pem" "$unit.key")
done
echo "certificates in $out: ${made[*]}"
