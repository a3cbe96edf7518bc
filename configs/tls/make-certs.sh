#!/bin/sh
# Makes the files of configs/zenoh-*-tls.json5 with openssl: a site CA and one certificate per
# bridge host, signed by it, for mutual TLS between the two bridges (docs/deployment.md, "TLS").
#
#   make-certs.sh DIR NAME=SAN [NAME=SAN ...]
#   make-certs.sh /etc/ac3mpc/tls plant=IP:10.0.0.2 controllers=IP:10.0.0.3
#
# SAN is the subjectAltName the other bridge connects to (IP:a.b.c.d or DNS:host.name). Writes
# DIR/ca.pem and DIR/ca.key once (an existing CA is kept, so a host added later is signed by
# the same one), and DIR/NAME.pem, DIR/NAME.key per host (replaced). Keys are P-256, readable
# by the owner only. Copy ca.pem and a host's own pair to that host; ca.key stays off both.
set -eu

if [ "$#" -lt 2 ]; then
    echo "usage: $0 DIR NAME=SAN [NAME=SAN ...]  (SAN: IP:a.b.c.d or DNS:name)" >&2
    exit 2
fi
dir=$1
shift
for pair in "$@"; do
    case $pair in
        *=IP:?* | *=DNS:?*) ;;
        *)
            echo "$0: '$pair': expected NAME=IP:address or NAME=DNS:name" >&2
            exit 2
            ;;
    esac
done
mkdir -p "$dir"
umask 077
ec="-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes"
if [ ! -f "$dir/ca.pem" ]; then
    # shellcheck disable=SC2086
    openssl req -x509 $ec -keyout "$dir/ca.key" -out "$dir/ca.pem" -days 3650 \
        -subj "/CN=ac3mpc bridge CA" \
        -addext "basicConstraints=critical,CA:TRUE" \
        -addext "keyUsage=critical,keyCertSign,cRLSign" 2>/dev/null
fi
ext=$(mktemp)
trap 'rm -f "$ext" "$dir"/*.csr' EXIT
for pair in "$@"; do
    name=${pair%%=*}
    san=${pair#*=}
    # shellcheck disable=SC2086
    openssl req -new $ec -keyout "$dir/$name.key" -out "$dir/$name.csr" \
        -subj "/CN=$name" 2>/dev/null
    printf 'subjectAltName=%s\nbasicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n' \
        "$san" >"$ext"
    openssl x509 -req -in "$dir/$name.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca.key" \
        -CAcreateserial -days 825 -out "$dir/$name.pem" -extfile "$ext" 2>/dev/null
    echo "$dir/$name.pem ($san), $dir/$name.key"
done
