#!/usr/bin/env bash
# Makes a throwaway PKI for the security tests (tests/e2e/security_e2e_test.cc and
# clients/python/tests/test_security.py) with the openssl CLI; nothing of it is committed.
#
#   tests/e2e/make_test_pki.sh DIR
#
# Writes into DIR (created), every key unencrypted P-256, every certificate valid 2 days:
#   ca.pem ca.key                 the test CA
#   server.pem server.key         CN=localhost, SAN DNS:localhost DNS:vla-server (the k8s
#                                 Service name deploy/k8s/tls's probes check) IP:127.0.0.1,
#                                 signed by ca
#   client-a.pem client-a.key     CN=robot-a, clientAuth, signed by ca
#   client-b.pem client-b.key     CN=robot-b, clientAuth, signed by ca
#   rogue-ca.pem rogue-ca.key     another CA, which the server does not trust
#   rogue.pem rogue.key           CN=robot-a, signed by rogue-ca
# Exit status 0, or openssl's on failure (with its message on stderr).
set -euo pipefail
dir=${1:?usage: make_test_pki.sh DIR}
mkdir -p "$dir"
cd "$dir"
days=2

key() { openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$1.key" 2>/dev/null; }

ca() {  # ca NAME CN
  key "$1"
  openssl req -x509 -new -key "$1.key" -subj "/CN=$2" -days "$days" -out "$1.pem" \
    -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign"
}

leaf() {  # leaf NAME CN ISSUER EXTENSIONS
  key "$1"
  openssl req -new -key "$1.key" -subj "/CN=$2" -out "$1.csr"
  printf '%b\n' "$4" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA "$3.pem" -CAkey "$3.key" -CAcreateserial -days "$days" \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}

ca ca "vla test CA"
ca rogue-ca "vla rogue CA"
leaf server localhost ca \
  "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth\nsubjectAltName=DNS:localhost,DNS:vla-server,IP:127.0.0.1"
client_ext="basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=clientAuth"
leaf client-a robot-a ca "$client_ext"
leaf client-b robot-b ca "$client_ext"
leaf rogue robot-a rogue-ca "$client_ext"
rm -f ./*.srl
