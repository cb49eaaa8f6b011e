#!/bin/sh
# Make the TLS material of the compose deployment: a private CA and one certificate per role, signed by it.
#   docker/make-certs.sh [DIR]        (default: docker/certs next to this script; existing files are kept)
# Roles (the certificate's common name is what the router's access control checks):
#   router     the router's listener (names: router, localhost)
#   planner    planner daemons: may serve ippc/planner/** (declare the queryable and the liveliness token)
#   evaluator  clients: may query planners and list them, never serve
# Every service gets only its own key. The keys are deployment secrets: keep DIR to yourself (the containers read
# them as uid 1000, so the files are world-readable inside DIR; restrict DIR itself if others share the host).
set -eu
dir=${1:-$(dirname "$0")/certs}
mkdir -p "$dir"
cd "$dir"
ec="-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes"
if [ ! -f ca.pem ]; then
    # shellcheck disable=SC2086
    openssl req -x509 $ec -keyout ca.key -out ca.pem -days 825 -subj "/CN=ippc-ca" 2>/dev/null
fi
for role in router planner evaluator; do
    [ -f "$role.pem" ] && continue
    # shellcheck disable=SC2086
    openssl req $ec -keyout "$role.key" -out "$role.csr" -subj "/CN=$role" 2>/dev/null
    printf 'subjectAltName=DNS:%s,DNS:localhost\nbasicConstraints=CA:FALSE\n' "$role" > "$role.ext"
    openssl x509 -req -in "$role.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$role.pem" -days 825 \
        -extfile "$role.ext" 2>/dev/null
    rm -f "$role.csr" "$role.ext"
    chmod 644 "$role.key"
done
chmod 600 ca.key
echo "certificates in $dir: ca.pem, router/planner/evaluator .pem and .key"
