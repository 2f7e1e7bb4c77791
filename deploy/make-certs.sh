#!/usr/bin/env bash
# Create a certificate authority for one home and a certificate per machine, for TLS with
# mutual authentication (zenoh between edge nodes, router and fusion service; the MQTT broker).
#
#   deploy/make-certs.sh DIR NAME[=SAN,SAN…]…
#
#   deploy/make-certs.sh /etc/cirrus/pki router=DNS:router.lan,IP:192.168.1.2 fusion edge-1 edge-2
#
# writes, in DIR (mode 0700):
#   ca.pem, ca-key.pem        the authority (created once; kept and reused on later runs —
#                             keep ca-key.pem offline, it signs every other certificate)
#   NAME.pem, NAME-key.pem    per machine: EC P-256 key (PKCS#8), certificate valid 10 years
#                             for server and client use, subject CN=NAME, subject alternative
#                             names DNS:NAME plus the SANs given after `=`
# Copy ca.pem, NAME.pem and NAME-key.pem to the machine NAME. An existing NAME is not
# overwritten (delete its two files to renew it). Needs openssl.
set -euo pipefail
if [ $# -lt 2 ]; then
    sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'
    exit 64
fi
command -v openssl >/dev/null || { echo "make-certs.sh: openssl is needed (apt-get install openssl)" >&2; exit 69; }
dir="$1"
shift
install -d -m 0700 "$dir"
cd "$dir"
days=3650
if [ ! -e ca.pem ]; then
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out ca-key.pem 2>/dev/null
    openssl req -x509 -new -key ca-key.pem -sha256 -days "$days" -subj "/CN=Cirrus home CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" -out ca.pem
    chmod 0600 ca-key.pem
    echo "created $dir/ca.pem"
fi
for spec in "$@"; do
    name="${spec%%=*}"
    extra=""
    [ "$spec" != "$name" ] && extra=",${spec#*=}"
    case "$name" in
        ''|*/*|.*) echo "make-certs.sh: bad name ${name@Q}" >&2; exit 64 ;;
    esac
    if [ -e "$name.pem" ]; then
        echo "kept $dir/$name.pem (delete it and $name-key.pem to renew)"
        continue
    fi
    ext="$(mktemp)"
    trap 'rm -f "$ext"' EXIT
    printf '%s\n' \
        "basicConstraints=critical,CA:FALSE" \
        "keyUsage=critical,digitalSignature,keyEncipherment" \
        "extendedKeyUsage=serverAuth,clientAuth" \
        "subjectAltName=DNS:$name$extra" >"$ext"
    openssl genpkey -algorithm EC -pkeyopt ec_paramgen_curve:P-256 -out "$name-key.pem" 2>/dev/null
    chmod 0600 "$name-key.pem"
    openssl req -new -key "$name-key.pem" -subj "/CN=$name" -out "$name.csr"
    openssl x509 -req -in "$name.csr" -CA ca.pem -CAkey ca-key.pem -CAcreateserial \
        -sha256 -days "$days" -extfile "$ext" -out "$name.pem" 2>/dev/null
    rm -f "$name.csr" "$ext"
    echo "created $dir/$name.pem"
done
