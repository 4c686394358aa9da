#!/bin/sh
# A certificate authority and one certificate per Zenoh node, with openssl.
#   sh make-certs.sh OUTDIR ROUTER_DNS_NAME
# For a plant, use your own PKI; keep *.key.pem readable by the hrsg user only.
set -eu
out=${1:-/etc/hrsg/tls}
router=${2:-router.plant.local}
mkdir -p "$out"
cd "$out"
printf 'subjectAltName=DNS:%s,DNS:localhost,IP:127.0.0.1\n' "$router" > san.cnf
openssl req -x509 -newkey rsa:2048 -nodes -days 825 -subj "/CN=hrsg-ca" \
    -keyout ca.key.pem -out ca.pem 2>/dev/null
for cn in router hrsg-historian hrsg-pipeline hrsg-viewer; do
    openssl req -newkey rsa:2048 -nodes -subj "/CN=$cn" -keyout "$cn.key.pem" \
        -out "$cn.csr" 2>/dev/null
    openssl x509 -req -in "$cn.csr" -CA ca.pem -CAkey ca.key.pem -CAcreateserial \
        -days 825 -extfile san.cnf -out "$cn.pem" 2>/dev/null
    rm -f "$cn.csr"
done
chmod 600 ./*.key.pem
echo "certificates in $out: ca.pem, router.pem, hrsg-historian.pem, hrsg-pipeline.pem, hrsg-viewer.pem"
